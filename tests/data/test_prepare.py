"""`prepare` on a micro synthetic world (written by `occvla synth`): round trip against the raw
nuScenes tables and NuScenes-QA json, the summary, and the atomic write."""

import json
import os

import numpy as np
import pytest
from nuscenes.can_bus.can_bus_api import NuScenesCanBus
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

from occvla.cli import main as occvla_main
from occvla.constants import CAMERA_NAMES, FUTURE_STEPS, HISTORY_STEPS
from occvla.data import records as records_module
from occvla.data.cot import parse_cot
from occvla.data.labeller import LabellerConfig, label_future_meta_action
from occvla.data.prepare import PrepareConfig, PrepareSources, prepare_split
from occvla.data.records import frame_path, read_index, read_record, write_record


def _tables(world):
    root = world / "nuscenes" / "v1.0-synth"
    return {name: json.loads((root / f"{name}.json").read_text()) for name in
            ("scene", "sample", "sample_data", "ego_pose", "sample_annotation", "calibrated_sensor", "sensor")}


def _ego_frame(pose, xyz):
    return Quaternion(pose["rotation"]).inverse.rotate(np.asarray(xyz) - np.asarray(pose["translation"]))


def test_devkit_loads_the_micro_world_and_prepare_matches_its_raw_tables(micro_world, micro_splits):
    nusc = NuScenes("v1.0-synth", str(micro_world / "nuscenes"), verbose=False)
    assert len(nusc.scene) >= 2 and len(nusc.sample) == sum(s["nbr_samples"] for s in nusc.scene)
    t = _tables(micro_world)
    samples = {s["token"]: s for s in t["sample"]}
    poses = {p["token"]: p for p in t["ego_pose"]}
    sensor_channel = {s["token"]: s["channel"] for s in t["sensor"]}
    cs_channel = {c["token"]: sensor_channel[c["sensor_token"]] for c in t["calibrated_sensor"]}
    key_data = {(d["sample_token"], cs_channel[d["calibrated_sensor_token"]]): d
                for d in t["sample_data"] if d["is_key_frame"]}
    occ3d_split = json.loads((micro_world / "occ3d" / "annotations.json").read_text())
    can = NuScenesCanBus(dataroot=str(micro_world / "nuscenes"))
    can_at = {(scene["name"], m["utime"]): m for scene in t["scene"]
              for m in can.get_messages(scene["name"], "pose", print_warnings=False)}
    checked = 0
    for split, split_dir in micro_splits.items():
        index = read_index(split_dir)
        expected_tokens = []
        for scene in (s for s in t["scene"] if s["name"] in occ3d_split[f"{split}_split"]):
            chain, token = [], scene["first_sample_token"]
            while token:
                chain.append(token)
                token = samples[token]["next"]
            expected_tokens += chain  # every key frame, scene ends included
            for i in range(len(chain)):
                record = read_record(split_dir, chain[i])
                pose_of = [poses[key_data[(tok, "LIDAR_TOP")]["ego_pose_token"]] for tok in chain]
                now = pose_of[i]
                # Steps before the scene start / after its end are (0, 0) and flagged invalid.
                history = [_ego_frame(now, pose_of[j]["translation"])[:2] if j >= 0 else np.zeros(2)
                           for j in range(i - HISTORY_STEPS, i)]
                future = [_ego_frame(now, pose_of[j]["translation"])[:2] if j < len(chain) else np.zeros(2)
                          for j in range(i + 1, i + 1 + FUTURE_STEPS)]
                np.testing.assert_allclose(record.ego_history, history, rtol=0, atol=1e-9)
                np.testing.assert_allclose(record.ego_future, future, rtol=0, atol=1e-9)
                assert record.history_valid == tuple(j >= 0 for j in range(i - HISTORY_STEPS, i))
                assert record.future_valid == tuple(j < len(chain) for j in range(i + 1, i + 1 + FUTURE_STEPS))
                # The world writes the CAN bus expansion: the ego state is its message at the key frame
                # (tests/data/test_prepare_can_bus.py; without the expansion, the poses' differences).
                message = can_at[(scene["name"], now["timestamp"])]
                np.testing.assert_allclose(record.velocity, message["vel"][:2], rtol=0, atol=1e-12)
                np.testing.assert_allclose(record.acceleration, message["accel"][:2], rtol=0, atol=1e-12)
                # Annotated agents: same count, centres in the ego frame.
                anns = [a for a in t["sample_annotation"] if a["sample_token"] == chain[i]]
                assert len(record.objects) == len(anns)
                by_instance = {o.instance_token: o for o in record.objects}
                for ann in anns:
                    np.testing.assert_allclose(by_instance[ann["instance_token"]].center_xyz,
                                               _ego_frame(now, ann["translation"]), atol=1e-9)
                assert [c.name for c in record.cameras] == list(CAMERA_NAMES)
                assert [c.path for c in record.cameras] == [key_data[(chain[i], n)]["filename"] for n in CAMERA_NAMES]
                assert record.occ_path == f"gts/{scene['name']}/{chain[i]}/labels.npz"
                if not record.has_full_future:  # the default min_future_steps is all 6
                    assert record.meta_action is None and record.cot.target == ""
                    continue
                # The label is the labeller's on the recorded future, and the CoT ends with it.
                assert record.meta_action == parse_cot(record.cot.target).action
                assert record.past_meta_action == parse_cot(record.cot.target).history
                lanes_free = label_future_meta_action(np.asarray(record.ego_future), np.asarray(record.velocity),
                                                      LabellerConfig())
                assert lanes_free.velocity == record.meta_action.velocity
                checked += 1
        assert [e.sample_token for e in index.entries] == expected_tokens
        # QA answers: exactly the file's questions for the prepared frames, in order.
        qa = json.loads((micro_world / "nuscenes_qa" / f"NuScenes_{split}_questions.json").read_text())["questions"]
        for entry in index.entries:
            # str(): the files hold count answers as JSON numbers, like the official ones.
            expected = [(q["question"], str(q["answer"]), q["num_hop"], q["template_type"])
                        for q in qa if q["sample_token"] == entry.sample_token]
            got = [(q.question, q.answer, q.num_hop, q.template_type) for q in read_record(split_dir, entry.sample_token).qa]
            assert got == expected and entry.num_qa == len(expected)
    assert checked >= 2


def test_records_read_back_bit_identical_and_summary_counts_add_up(micro_splits, tmp_path):
    split_dir = micro_splits["train"]
    summary = json.loads((split_dir / "summary.json").read_text())
    index = read_index(split_dir)
    assert summary["num_frames"] == len(index.entries) == summary["num_key_frames"] > 0
    labelled = summary["frame_sets"]["meta_action_and_planner_training"]
    assert sum(summary["meta_velocity"].values()) == sum(summary["meta_direction"].values()) == labelled
    assert labelled == sum(e.has_meta_action for e in index.entries)
    assert sum(summary["past_meta_action"].values()) == summary["num_frames"]
    assert summary["num_qa"] == sum(e.num_qa for e in index.entries)
    assert summary["num_skipped"] == 0 and summary["skipped"] == []
    (tmp_path / "frames").mkdir()
    for entry in index.entries:
        # read -> write reproduces the file byte for byte: every float survives exactly.
        write_record(tmp_path, read_record(split_dir, entry.sample_token))
        assert (frame_path(tmp_path, entry.sample_token).read_bytes()
                == frame_path(split_dir, entry.sample_token).read_bytes())


def test_same_world_prepares_to_byte_identical_splits(micro_world, micro_splits, tmp_path):
    again = tmp_path / "train"
    prepare_split(PrepareSources.synthetic(micro_world), "train", again)
    first = micro_splits["train"]
    names = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for name in names:
        if name.parts[0] != "index.json":  # the index records the absolute source roots (same here)
            assert (first / name).read_bytes() == (again / name).read_bytes(), name


def test_worker_processes_write_the_same_split(micro_world, micro_splits, tmp_path):
    parallel = tmp_path / "train"
    prepare_split(PrepareSources.synthetic(micro_world), "train", parallel, PrepareConfig(workers=2))
    first = micro_splits["train"]
    names = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(parallel) for p in parallel.rglob("*") if p.is_file())
    for name in names:
        if name.parts[0] != "index.json":
            assert (first / name).read_bytes() == (parallel / name).read_bytes(), name


def test_failed_or_interrupted_prepare_leaves_nothing_that_looks_complete(micro_world, tmp_path, monkeypatch):
    calls = {"n": 0}
    real_write = records_module.write_record

    def interrupt_after_one(split_dir, record):
        calls["n"] += 1
        if calls["n"] > 1:
            raise KeyboardInterrupt
        real_write(split_dir, record)

    monkeypatch.setattr("occvla.data.prepare_scene.write_record", interrupt_after_one)
    out = tmp_path / "prep"
    with pytest.raises(KeyboardInterrupt):
        prepare_split(PrepareSources.synthetic(micro_world), "train", out)
    assert os.listdir(tmp_path) == []  # neither the split nor its temporary directory


def test_prepare_cli_writes_a_split_and_reports_errors(micro_world, tmp_path, capsys):
    out = tmp_path / "cli_prep"
    assert occvla_main(["prepare", "--synthetic", str(micro_world), "--split", "train", "--out", str(out)]) == 0
    assert (out / "summary.json").is_file() and "frames" in capsys.readouterr().out
    assert occvla_main(["prepare", "--synthetic", str(micro_world), "--split", "train", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert occvla_main(["prepare", "--nuscenes", str(tmp_path), "--split", "val", "--out", str(tmp_path / "x")]) == 2
    assert "missing --version --occ3d" in capsys.readouterr().err


def _split_key_frames(world, split: str) -> list[str]:
    """The sample tokens of a split's scenes, counted in the world's own sample table."""
    t = _tables(world)
    names = json.loads((world / "occ3d" / "annotations.json").read_text())[f"{split}_split"]
    scene_tokens = {s["token"] for s in t["scene"] if s["name"] in names}
    return [s["token"] for s in t["sample"] if s["scene_token"] in scene_tokens]


def test_every_key_frame_of_the_val_split_is_prepared_for_qa_and_occupancy(micro_world, micro_splits):
    key_frames = _split_key_frames(micro_world, "val")
    summary = json.loads((micro_splits["val"] / "summary.json").read_text())
    index = read_index(micro_splits["val"])
    # The Occ3D / NuScenes-QA protocol: every key frame is scored (no scene-end trimming).
    assert summary["frame_sets"]["qa_and_occupancy"] == summary["num_frames"] == len(key_frames) > 0
    assert sorted(e.sample_token for e in index.entries) == sorted(key_frames)
    qa = json.loads((micro_world / "nuscenes_qa" / "NuScenes_val_questions.json").read_text())["questions"]
    assert summary["num_qa"] == len(qa) and summary["qa_dropped_outside_prepared_frames"] == 0
    assert summary["frame_sets"]["qa_with_questions"] == len({q["sample_token"] for q in qa})
    # Planning L2 / collision: only frames with all 6 future key frames (the last 6 of a scene have fewer).
    scenes = {}
    for entry in index.entries:
        scenes[entry.scene_name] = scenes.get(entry.scene_name, 0) + 1
    full_future = sum(max(n - FUTURE_STEPS, 0) for n in scenes.values())
    assert summary["frame_sets"]["planning_l2_collision"] == full_future
    assert summary["frame_sets"]["meta_action_and_planner_training"] == full_future  # default: all 6 needed
    assert summary["frames_with_padded_history"] == HISTORY_STEPS * len(scenes)


def test_first_frames_of_a_scene_have_padded_flagged_history_and_an_unknown_past(micro_splits):
    index = read_index(micro_splits["train"])
    scene = index.entries[0].scene_name
    records = [read_record(micro_splits["train"], e.sample_token) for e in index.entries if e.scene_name == scene]
    assert [r.frame_index for r in records] == list(range(len(records)))
    for i, record in enumerate(records[: HISTORY_STEPS + 1]):
        assert record.history_valid == tuple(step >= HISTORY_STEPS - i for step in range(HISTORY_STEPS))
        padded = np.asarray(record.ego_history)[~np.asarray(record.history_valid)]
        assert (padded == 0).all()
    # Fewer than 2 past key frames: the past meta action is "unknown" in the prompt and the CoT.
    for record in records[:2]:
        assert record.past_meta_action is None and record.cot.prompt.startswith("Past meta action: unknown.")
        assert record.meta_action is not None and parse_cot(record.cot.target).history is None
    for record in records[2:]:
        assert record.past_meta_action is not None and "unknown" not in record.cot.prompt
    # the world's ego drives from its first key frame on: the CAN bus says so (the poses cannot)
    assert records[0].velocity[0] > 0


def test_min_future_steps_sets_which_frames_are_labelled_never_which_are_prepared(micro_world, micro_splits,
                                                                                   tmp_path, capsys):
    out = tmp_path / "val3"
    assert occvla_main(["prepare", "--synthetic", str(micro_world), "--split", "val", "--out", str(out),
                        "--min-future-steps", "3", "--tokenizer-from", str(micro_splits["train"] / "tokenizer")]) == 0
    assert "planning L2 / collision" in capsys.readouterr().out
    default = json.loads((micro_splits["val"] / "summary.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_frames"] == default["num_frames"] and summary["min_future_steps"] == 3
    assert summary["frame_sets"]["planning_l2_collision"] == default["frame_sets"]["planning_l2_collision"]
    labelled = summary["frame_sets"]["meta_action_and_planner_training"]
    scenes = {e.scene_name for e in read_index(out).entries}
    # Per scene, the frames with 3, 4 and 5 future key frames join the labelled set.
    assert labelled == default["frame_sets"]["meta_action_and_planner_training"] + 3 * len(scenes)
    for entry in read_index(out).entries:
        record = read_record(out, entry.sample_token)
        assert (record.meta_action is not None) == (sum(record.future_valid) >= 3) == entry.has_meta_action
    assert occvla_main(["prepare", "--synthetic", str(micro_world), "--split", "val", "--out", str(tmp_path / "x"),
                        "--min-future-steps", "0"]) == 2
    assert "min_future_steps must be an int in [1, 6]" in capsys.readouterr().err
