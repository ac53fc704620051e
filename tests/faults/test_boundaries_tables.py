"""nuScenes tables: a missing or ill-typed field, or a token pointing at no record, stops prepare with
exit 2 and a message naming the table file, the record and the field; `--skip-bad` skips the frames it
touches and lists each with that reason. Then any JSON value in any field: a split or a project error.
(Missing / non-JSON tables, NaN ego poses, bad images and labels: tests/data/test_prepare_bad_input.py.)"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_scene_split
from occvla.data.prepare_config import PrepareConfig, PrepareSources
from occvla.data.prepare_scene import ScenePreparer

from .boundaries_world import (
    DELETE,
    TABLES,
    copy_tree,
    copy_world,
    edit_record,
    key_data,
    one_scene_world,
    prepare_train,
    strict_then_skip,
    table,
    train_chain,
)


def test_an_annotation_without_translation_is_named_and_skippable(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    ann = next(a for a in table(world, "sample_annotation") if a["sample_token"] == chain[-1])
    edit_record(world, "sample_annotation", ann["token"], translation=DELETE)
    message = (f"{world / TABLES}/sample_annotation.json record {ann['token']!r} field 'translation' must be a "
               "list of 3 numbers, got None")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    # The last frame reads it as an object, the 6 before as a future agent.
    assert [s["key"] for s in summary["skipped"]] == chain[-7:]


def test_sample_data_pointing_at_a_missing_ego_pose_is_named_and_skippable(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    data = key_data(world, chain[-1], "LIDAR_TOP")
    edit_record(world, "sample_data", data["token"], ego_pose_token="no-such-pose")
    message = (f"{world / TABLES}/sample_data.json record {data['token']!r} field 'ego_pose_token' points at "
               f"ego_pose 'no-such-pose', which {world / TABLES}/ego_pose.json does not hold")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == chain[-7:]  # every frame whose window holds that pose


def test_an_ego_pose_translation_that_is_no_list_of_numbers_is_named(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    pose_token = key_data(world, chain[-1], "LIDAR_TOP")["ego_pose_token"]
    edit_record(world, "ego_pose", pose_token, translation="abc")
    message = (f"{world / TABLES}/ego_pose.json record {pose_token!r} field 'translation' must be a list of 3 "
               "numbers, got 'abc'")
    strict_then_skip(world, tmp_path, capsys, message)


def test_a_scene_whose_sample_chain_loops_is_named_and_skippable(tmp_path, capsys):
    world = copy_world(tmp_path)
    scene, chain = train_chain(world)
    edit_record(world, "sample", chain[-1], next=chain[2])
    assert prepare_train(world, tmp_path / "strict") == 2
    assert f"leads back to sample {chain[2]!r}: the scene's sample.next chain is a loop" in capsys.readouterr().err
    # The train split has one scene: skipping it leaves no frame, which is refused too, naming the scene.
    assert prepare_train(world, tmp_path / "lenient", "--skip-bad") == 2
    err = capsys.readouterr().err
    assert "produced no frames" in err and f"scene:{scene}" in err and "is a loop" in err
    assert not (tmp_path / "lenient").exists()


# --- any JSON value in any field -------------------------------------------------------------------

_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
# The tables prepare reads (through the devkit or itself).
_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation", "instance",
           "category", "attribute", "sensor", "log", "map")


@pytest.fixture(scope="module")
def fuzz_world(tmp_path_factory) -> Path:
    return copy_tree(one_scene_world(), tmp_path_factory.mktemp("fuzz") / "world")


@settings(derandomize=True, database=None, max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), table_name=st.sampled_from(_TABLES), value=_JSON | st.just(DELETE), skip_bad=st.booleans())
def test_any_json_value_in_any_table_field_gives_records_or_a_data_format_error(fuzz_world, data, table_name, value,
                                                                              skip_bad):
    world = fuzz_world
    path = world / TABLES / f"{table_name}.json"
    original = path.read_text()
    rows = json.loads(original)
    row = rows[data.draw(st.integers(0, len(rows) - 1), label="record")]
    field = data.draw(st.sampled_from(sorted(row)), label="field")
    if value is DELETE:
        del row[field]
    else:
        row[field] = value
    path.write_text(json.dumps(rows))
    out = world.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    (out / "frames").mkdir(parents=True)
    try:
        preparer = ScenePreparer(PrepareSources.synthetic(world), "train",
                                 PrepareConfig(verify_images=False, skip_bad=skip_bad))
        for name in load_scene_split(world / "occ3d", "train"):
            result = preparer.prepare_scene(name, out)
            assert len(result.written) + len(result.skipped) >= 1
    except DataFormatError:
        pass  # a project error: its message names the file (checked case by case above)
    finally:
        path.write_text(original)
