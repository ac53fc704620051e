"""Every bad input of issue 2, on a copy of the micro world: a clear error naming the file / record
/ field, or with skip_bad the frame (scene, question) skipped and listed with its reason."""

import json
import os
import re

import numpy as np
import pytest

from occvla.data.errors import DataFormatError
from occvla.data.prepare import PrepareConfig, PrepareSources, prepare_split

TABLES = "nuscenes/v1.0-synth"


def _table(world, name):
    return json.loads((world / TABLES / f"{name}.json").read_text())


def _write_table(world, name, rows):
    (world / TABLES / f"{name}.json").write_text(json.dumps(rows))


def _train_scene_chain(world):
    """(scene name, sample tokens in order) of the first train scene."""
    train = json.loads((world / "occ3d" / "annotations.json").read_text())["train_split"]
    scene = next(s for s in _table(world, "scene") if s["name"] == train[0])
    samples = {s["token"]: s for s in _table(world, "sample")}
    chain, token = [], scene["first_sample_token"]
    while token:
        chain.append(token)
        token = samples[token]["next"]
    return scene["name"], chain


def _key_data(world, sample_token, channel):
    sensors = {s["token"]: s["channel"] for s in _table(world, "sensor")}
    channel_of = {c["token"]: sensors[c["sensor_token"]] for c in _table(world, "calibrated_sensor")}
    return next(d for d in _table(world, "sample_data")
                if d["sample_token"] == sample_token and d["is_key_frame"]
                and channel_of[d["calibrated_sensor_token"]] == channel)


def _prepare(world, out, skip_bad=False, workers=1):
    return prepare_split(PrepareSources.synthetic(world), "train", out, PrepareConfig(skip_bad=skip_bad, workers=workers))


def _expect_error_then_skip(world, tmp_path, message, key):
    with pytest.raises(DataFormatError, match=message):
        _prepare(world, tmp_path / "strict")
    assert not (tmp_path / "strict").exists()
    summary = _prepare(world, tmp_path / "lenient", skip_bad=True)
    assert any(s["key"] == key and re.search(message, s["reason"]) for s in summary["skipped"]), summary["skipped"]
    index = json.loads((tmp_path / "lenient" / "index.json").read_text())
    assert key not in [e["sample_token"] for e in index["entries"]]
    return summary


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_bad_camera_image(world_copy, tmp_path, damage):
    _, chain = _train_scene_chain(world_copy)
    token = chain[4]
    path = world_copy / "nuscenes" / _key_data(world_copy, token, "CAM_BACK_LEFT")["filename"]
    if damage == "missing":
        path.unlink()
        message = r"CAM_BACK_LEFT\S*\.jpg \(CAM_BACK_LEFT\) is missing"
    else:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        message = r"CAM_BACK_LEFT\) is unreadable"
    _expect_error_then_skip(world_copy, tmp_path, message, token)


@pytest.mark.parametrize("damage", ["missing", "truncated", "shape", "dtype"])
def test_bad_occupancy_label(world_copy, tmp_path, damage):
    scene, chain = _train_scene_chain(world_copy)
    token = chain[5]
    path = world_copy / "occ3d" / "gts" / scene / token / "labels.npz"
    good = np.zeros((200, 200, 16), np.uint8)
    if damage == "missing":
        path.unlink()
        message = "Occ3D label file is missing"
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:100])
        message = "not a readable npz"
    elif damage == "shape":
        np.savez_compressed(path, semantics=good[:, :, :8], mask_lidar=good, mask_camera=good)
        message = r"'semantics' has shape \(200, 200, 8\)"
    else:
        np.savez_compressed(path, semantics=good, mask_lidar=good, mask_camera=good.astype(np.float32))
        message = "'mask_camera' has dtype float32"
    _expect_error_then_skip(world_copy, tmp_path, message, token)


def test_qa_record_of_a_sample_outside_the_version_is_skipped_and_counted(world_copy, tmp_path):
    # The official question files cover v1.0-trainval; with v1.0-mini most samples are not loaded.
    path = world_copy / "nuscenes_qa" / "NuScenes_train_questions.json"
    content = json.loads(path.read_text())
    content["questions"].insert(1, {"split": "train", "sample_token": "no-such-sample", "question": "Is it?",
                                    "answer": "yes", "num_hop": 0, "template_type": "exist"})
    path.write_text(json.dumps(content))
    summary = _prepare(world_copy, tmp_path / "strict")
    assert summary["qa_skipped_sample_not_in_version"] == 1 and summary["skipped"] == []
    assert summary["num_qa"] + summary["qa_dropped_outside_prepared_frames"] == len(content["questions"]) - 1


def test_non_finite_ego_pose_skips_every_frame_whose_window_touches_it(world_copy, tmp_path):
    _, chain = _train_scene_chain(world_copy)
    pose_token = _key_data(world_copy, chain[-1], "LIDAR_TOP")["ego_pose_token"]
    poses = _table(world_copy, "ego_pose")
    for pose in poses:
        if pose["token"] == pose_token:
            pose["translation"][0] = float("nan")
    _write_table(world_copy, "ego_pose", poses)  # json writes NaN, which Python's json reads back
    # The scene's last pose is in the window (6 ahead) of its last 7 frames, the last one included.
    summary = _expect_error_then_skip(world_copy, tmp_path, f"ego_pose {pose_token} has non-finite", chain[-7])
    assert [s["key"] for s in summary["skipped"]] == chain[-7:]


def test_a_one_key_frame_scene_is_prepared_with_no_history_no_future_and_no_label(world_copy, tmp_path):
    scene, chain = _train_scene_chain(world_copy)
    samples = _table(world_copy, "sample")
    for sample in samples:  # cut the scene after its first key frame
        if sample["token"] == chain[0]:
            sample["next"] = ""
    _write_table(world_copy, "sample", samples)
    # Every key frame is prepared, however short its scene (in a worker process too).
    summary = _prepare(world_copy, tmp_path / "strict", workers=2)
    assert summary["num_skipped"] == 0
    content = json.loads((tmp_path / "strict" / "frames" / f"{chain[0]}.json").read_text())
    assert content["history_valid"] == [False] * 4 and content["future_valid"] == [False] * 6
    assert content["meta_action"] is None and content["past_meta_action"] is None
    # No previous pose, so no pose difference: the speed is the CAN bus's (the world writes it), never
    # a forward difference; without the expansion it is 0 (tests/data/test_prepare_can_bus.py).
    assert content["velocity"][0] > 0 and summary["ego_state_source"] == {"can_bus": summary["num_frames"]}
    assert content["cot"]["target"] == "" and content["cot"]["prompt"].startswith("Past meta action: unknown.")
    assert content["description"]["target"].startswith("Scene: ")


def test_dataroot_missing_a_table(world_copy, tmp_path):
    os.remove(world_copy / TABLES / "sample_annotation.json")
    for skip_bad in (False, True):  # nothing can be skipped without a table
        with pytest.raises(DataFormatError, match="v1.0-synth: nuScenes dataroot is missing table.s. sample_annotation.json"):
            _prepare(world_copy, tmp_path / "out", skip_bad=skip_bad)
    assert os.listdir(tmp_path) == ["world"]


def test_without_image_decoding_missing_and_empty_images_are_still_caught(world_copy, tmp_path):
    _, chain = _train_scene_chain(world_copy)
    path = world_copy / "nuscenes" / _key_data(world_copy, chain[4], "CAM_FRONT")["filename"]
    path.write_bytes(b"")
    config = PrepareConfig(verify_images=False)
    with pytest.raises(DataFormatError, match=r"\(CAM_FRONT\) is empty"):
        prepare_split(PrepareSources.synthetic(world_copy), "train", tmp_path / "out", config)


def test_a_table_that_is_not_json_is_named(world_copy, tmp_path):
    (world_copy / TABLES / "visibility.json").write_text("[{not json")
    with pytest.raises(DataFormatError, match=r"visibility.json: nuScenes table is not valid JSON"):
        _prepare(world_copy, tmp_path / "out")
