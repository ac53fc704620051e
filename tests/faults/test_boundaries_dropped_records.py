"""Nothing prepare reads is dropped unseen. A non-finite number in an annotation is a corrupt record:
refused naming it (`--skip-bad` skips and lists the frames reading it; before, the box was left out, and
a frame whose every box was bad became "no relevant objects nearby"). Two scenes with one name, a scene
listed twice in the Occ3D split, two records with one token, a sample chain running into another scene:
each kept one record of two, or counted one twice; each is refused, `--skip-bad` or not (the duplicate
ones: prepare cannot choose which record is meant)."""

from __future__ import annotations

import json

import pytest

from .boundaries_world import (
    TABLES,
    copy_world,
    edit_record,
    prepare_train,
    strict_then_skip,
    table,
    train_chain,
    write_table,
)

NAN = float("nan")


@pytest.mark.parametrize(("field", "value"), [
    ("size", [NAN, 4.6, 1.7]), ("translation", [1.0, NAN, 0.0]), ("rotation", [NAN, 0.0, 0.0, 1.0])])
def test_a_non_finite_annotation_is_refused_naming_it_not_dropped(field, value, tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    ann = next(a for a in table(world, "sample_annotation") if a["sample_token"] == chain[-1])
    edit_record(world, "sample_annotation", ann["token"], **{field: value})
    message = (f"{world / TABLES}/sample_annotation.json record {ann['token']!r} field {field!r} holds a "
               f"non-finite number {value}")
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert [s["key"] for s in summary["skipped"]] == chain[-7:]  # its frame, and the 6 with it as a future agent
    assert summary["num_skipped_by_reason"] == {f"sample_annotation.{field}": 7}  # counted by reason


def test_a_frame_whose_every_annotation_is_non_finite_is_skipped_not_described_as_empty(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    anns = table(world, "sample_annotation")
    bad = [a for a in anns if a["sample_token"] == chain[3]]
    assert len(bad) > 1
    for ann in bad:
        ann["translation"][0] = NAN
    write_table(world, "sample_annotation", anns)
    message = f"{world / TABLES}/sample_annotation.json record "
    summary = strict_then_skip(world, tmp_path, capsys, message)
    assert all("field 'translation' holds a non-finite number" in s["reason"] for s in summary["skipped"])
    # Frame 3 itself and the 3 before it, whose future agents it holds (they had lost every agent there).
    assert [s["key"] for s in summary["skipped"]] == chain[:4]


def _refused_even_with_skip_bad(world, tmp_path, capsys, message: str) -> None:
    for flags in ((), ("--skip-bad",)):
        assert prepare_train(world, tmp_path / "out", *flags) == 2
        err = capsys.readouterr().err
        assert message in err, err
        assert not (tmp_path / "out").exists()


def test_two_scenes_with_one_name_are_refused_naming_both_records(tmp_path, capsys):
    world = copy_world(tmp_path)
    name, _ = train_chain(world)
    scenes = table(world, "scene")
    other = next(s for s in scenes if s["name"] != name)
    other["name"] = name
    write_table(world, "scene", scenes)
    first, second = (s["token"] for s in scenes)
    _refused_even_with_skip_bad(world, tmp_path, capsys,
                                f"{world / TABLES}/scene.json records {first!r} and {second!r} both have name "
                                f"{name!r}: scene names must be unique")


def test_a_scene_listed_twice_in_the_occ3d_split_is_refused(tmp_path, capsys):
    world = copy_world(tmp_path)
    path = world / "occ3d" / "annotations.json"
    content = json.loads(path.read_text())
    content["train_split"] = content["train_split"] * 2
    path.write_text(json.dumps(content))
    _refused_even_with_skip_bad(world, tmp_path, capsys,
                                f"{path}: field 'train_split' lists scene(s) {content['train_split'][0]!r} more than "
                                "once")


def test_two_records_with_one_token_are_refused_naming_the_table_and_token(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    anns = table(world, "sample_annotation")
    position = next(i for i, a in enumerate(anns) if a["sample_token"] == chain[2])
    anns.append({**anns[position], "translation": [0.0, 0.0, 0.0]})  # the devkit would read this one only
    write_table(world, "sample_annotation", anns)
    _refused_even_with_skip_bad(world, tmp_path, capsys,
                                f"{world / TABLES}/sample_annotation.json: records {position} and {len(anns) - 1} both "
                                f"have token {anns[position]['token']!r}: tokens must be unique")


def test_a_sample_chain_running_into_another_scene_is_refused_naming_the_link(tmp_path, capsys):
    world = copy_world(tmp_path)
    name, chain = train_chain(world)
    scenes = table(world, "scene")
    other = next(s for s in scenes if s["name"] != name)
    edit_record(world, "sample", other["last_sample_token"], next=chain[0])  # its frames would be written twice
    path = world / "occ3d" / "annotations.json"
    content = json.loads(path.read_text())
    content["train_split"] = [name, other["name"]]
    path.write_text(json.dumps(content))
    train_scene = next(s for s in scenes if s["name"] == name)
    message = (f"{world / TABLES}/sample.json record {other['last_sample_token']!r} field 'next' leads to sample "
               f"{chain[0]!r}, whose field 'scene_token' is {train_scene['token']!r}, not this scene's "
               f"{other['token']!r}")
    assert prepare_train(world, tmp_path / "strict") == 2
    assert message in capsys.readouterr().err
    assert prepare_train(world, tmp_path / "lenient", "--skip-bad") == 0
    summary = json.loads((tmp_path / "lenient" / "summary.json").read_text())
    assert summary["skipped"] == [{"key": f"scene:{other['name']}", "reason": message}]
    assert summary["num_scenes"] == 1 and summary["num_frames"] == len(chain)
