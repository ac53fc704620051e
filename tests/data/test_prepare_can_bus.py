"""prepare's ego state from the nuScenes CAN bus expansion (occvla/data/can_bus.py): the first key
frame of a causal-world scene gets the simulator's true speed (the poses cannot tell it), a world
without the expansion prepares as before, a gap falls back with its reason counted, and a malformed
file is refused naming the file and the field."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from occvla.data.can_bus import BLACKLISTED, MATCH_TOLERANCE_US, NO_CAN_BUS_DIR, UNNAMED, CanBusReader
from occvla.data.errors import DataFormatError
from occvla.data.prepare import PrepareConfig, PrepareSources, prepare_split
from occvla.data.records import read_index, read_record
from occvla.sim.scenario import simulate_scene
from occvla.sim.synth import SynthConfig, synthesize

# One causal-world scene of 3 key frames at 32 px: seed 2's scene 0 is at 7.05 m/s after a 5 s burn-in.
V2_SEED, V2_FRAMES = 2, 3


@pytest.fixture(scope="module")
def v2_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("can") / "world"
    synthesize(SynthConfig(out=out, scenes=1, frames_per_scene=V2_FRAMES, image_size=32, seed=V2_SEED, workers=1,
                           val_fraction=0.0, world_version=2), progress=False)
    return out


def _records(split_dir):
    return [read_record(split_dir, e.sample_token) for e in read_index(split_dir).entries]


def _prepare(world, out, split="train"):
    return prepare_split(PrepareSources.synthetic(world), split, out, PrepareConfig(verify_images=False))


def test_first_key_frame_of_a_causal_scene_gets_the_simulators_speed(v2_world, tmp_path):
    summary = _prepare(v2_world, tmp_path / "train")
    records = _records(tmp_path / "train")
    sim = simulate_scene(V2_SEED, 0, V2_FRAMES, world_version=2)
    assert sim.ego_track.first_frame_step > 0 and sim.ego_speeds[0] > 5.0  # mid-drive at its first key frame
    for record in records:
        f = record.frame_index
        np.testing.assert_allclose(record.velocity, (sim.ego_speeds[f], 0.0), rtol=0, atol=1e-6)
        accel = sim.ego_track.accels[sim.ego_track.first_frame_step + f]
        np.testing.assert_allclose(record.acceleration[0], accel, rtol=0, atol=1e-6)
    assert summary["ego_state_source"] == {"can_bus": len(records)} and summary["ego_state_fallback"] == {}


def test_a_world_without_can_bus_prepares_as_before(micro_world, micro_splits, tmp_path):
    world = shutil.copytree(micro_world, tmp_path / "world")
    shutil.rmtree(world / "nuscenes" / "can_bus")
    summary = prepare_split(PrepareSources.synthetic(world), "train", tmp_path / "train",
                            tokenizer_from=micro_splits["train"] / "tokenizer")
    without, with_can = _records(tmp_path / "train"), _records(micro_splits["train"])
    assert [r.sample_token for r in without] == [r.sample_token for r in with_can]
    n = len(without)
    assert summary["ego_state_source"] == {"ego_pose": n} and summary["ego_state_fallback"] == {NO_CAN_BUS_DIR: n}
    for old, new in zip(without, with_can, strict=True):
        # only the ego state differs; labels, texts and trajectories are the poses' either way (repr: an
        # object's unknown velocity is NaN, which no NaN equals)
        assert repr(dataclasses.replace(new, velocity=old.velocity, acceleration=old.acceleration)) == repr(old)
        history = np.asarray(old.ego_history)
        if old.frame_index >= 1:  # the backward difference over the last key-frame interval
            np.testing.assert_allclose(old.velocity, -history[-1] / 0.5, rtol=0, atol=1e-9)
        else:
            assert old.velocity == (0.0, 0.0) and new.velocity[0] > 0
        if old.frame_index < 2:
            assert old.acceleration == (0.0, 0.0)


def _pose_file(world):
    return world / "nuscenes" / "can_bus" / "scene-0000_pose.json"


def _edit_first_message(world, edit):
    path = _pose_file(world)
    messages = json.loads(path.read_text())
    edit(messages)
    path.write_text(json.dumps(messages))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda m: m[0]["vel"].__setitem__(0, float("nan")), r"message \[0\] field 'vel' holds a non-finite number"),
    (lambda m: m[0].pop("accel"), r"message \[0\] has no field\(s\) 'accel'"),
    (lambda m: m[1].__setitem__("utime", m[0]["utime"]), r"message \[1\] field 'utime' \d+ is not later"),
    (lambda m: m[0].__setitem__("utime", 1.5), r"message \[0\] field 'utime' must be an integer"),
    (lambda m: m[0].__setitem__("vel", [1.0, 0.0]), r"message \[0\] field 'vel' must be a list of 3 numbers"),
])
def test_a_malformed_pose_file_is_refused_naming_file_and_field(v2_world, tmp_path, edit, message):
    world = shutil.copytree(v2_world, tmp_path / "world")
    _edit_first_message(world, edit)
    with pytest.raises(DataFormatError, match=rf"scene-0000_pose\.json: CAN bus pose file of scene-0000: {message}"):
        _prepare(world, tmp_path / "train")
    assert not (tmp_path / "train").exists()


def test_a_pose_file_that_is_not_json_or_not_a_list_is_refused(v2_world, tmp_path):
    world = shutil.copytree(v2_world, tmp_path / "world")
    _pose_file(world).write_text("[{")
    with pytest.raises(DataFormatError, match=r"scene-0000_pose\.json: .* is not readable JSON"):
        CanBusReader(world / "nuscenes").scene("scene-0000")
    _pose_file(world).write_text('{"utime": 1}')
    with pytest.raises(DataFormatError, match=r"scene-0000_pose\.json: .* must hold a list of messages, got a dict"):
        CanBusReader(world / "nuscenes").scene("scene-0000")


def test_a_gap_at_a_key_frame_falls_back_to_the_poses_and_is_counted(v2_world, tmp_path):
    world = shutil.copytree(v2_world, tmp_path / "world")
    first_key = json.loads((world / "nuscenes" / "v1.0-synth" / "sample.json").read_text())[0]["timestamp"]
    path = _pose_file(world)
    kept = [m for m in json.loads(path.read_text()) if abs(m["utime"] - first_key) > MATCH_TOLERANCE_US]
    path.write_text(json.dumps(kept))
    summary = _prepare(world, tmp_path / "train")
    records = _records(tmp_path / "train")
    assert summary["ego_state_source"] == {"can_bus": len(records) - 1, "ego_pose": 1}
    assert summary["ego_state_fallback"] == {"no_message_within_tolerance": 1}
    assert records[0].velocity == (0.0, 0.0) and records[1].velocity[0] > 0


def test_scenes_the_devkit_cannot_serve_fall_back(v2_world):
    reader = CanBusReader(v2_world / "nuscenes")
    assert 161 in reader.devkit.can_blacklist  # a nuScenes log without CAN data: the devkit refuses it
    assert reader.scene("scene-0161") == BLACKLISTED
    assert reader.scene("my-scene") == UNNAMED
    assert reader.scene("scene-0001") == "no_pose_file"
