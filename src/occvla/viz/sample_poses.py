"""Where each key frame was in the world, read from the nuScenes tables beside a prepared split: the ego
pose of the sample's LIDAR_TOP capture (nuScenes' convention for a sample's pose) and that capture's
file and calibration. A prepared record keeps everything in its ego frame; the world frame of a
recording needs these. Plain JSON reading, no devkit (the same tables `occvla synth` writes).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from occvla.data.errors import DataFormatError
from occvla.data.file_kind import not_a_regular_file
from occvla.data.safe_names import check_relative_path

LIDAR_CHANNEL = "LIDAR_TOP"


@dataclass(frozen=True)
class Pose:
    translation: tuple[float, float, float]  # metres
    rotation_wxyz: tuple[float, float, float, float]  # unit quaternion, nuScenes order


@dataclass(frozen=True)
class SamplePose:
    """A key frame's ego pose (world <- ego) and its LIDAR_TOP sweep (file and ego <- lidar)."""

    ego: Pose
    lidar_path: str  # relative to the dataroot
    lidar_to_ego: Pose


def _table(root: Path, name: str) -> list[dict]:
    path = root / f"{name}.json"
    problem = not_a_regular_file(path)
    if problem is not None:
        raise DataFormatError(f"{path}: nuScenes table {problem}")
    try:
        rows = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(rows, list):
        raise DataFormatError(f"{path}: a nuScenes table must be a list of rows")
    return rows


def _pose(row: dict, where: str) -> Pose:
    try:
        translation, rotation = tuple(float(v) for v in row["translation"]), tuple(float(v) for v in row["rotation"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(f"{where}: no numeric translation / rotation ({exc})") from exc
    if len(translation) != 3 or len(rotation) != 4:
        raise DataFormatError(f"{where}: translation needs 3 numbers and rotation 4 (w, x, y, z)")
    return Pose(translation, rotation)


def read_sample_poses(dataroot: Path, version: str, sample_tokens: set[str]) -> dict[str, SamplePose]:
    """The pose of each of `sample_tokens` (every one must have a LIDAR_TOP key-frame capture)."""
    root = Path(dataroot) / version
    try:
        channel_of = {s["token"]: s["channel"] for s in _table(root, "sensor")}
        calibrated = {c["token"]: c for c in _table(root, "calibrated_sensor")}
        poses = {p["token"]: p for p in _table(root, "ego_pose")}
        found: dict[str, SamplePose] = {}
        for row in _table(root, "sample_data"):
            token = row["sample_token"]
            if token not in sample_tokens or not row["is_key_frame"]:
                continue
            calib = calibrated[row["calibrated_sensor_token"]]
            if channel_of[calib["sensor_token"]] != LIDAR_CHANNEL:
                continue
            where = f"{root / 'sample_data.json'} row {row['token']}"
            lidar_path = check_relative_path(row["filename"], f"{where} field 'filename'")
            found[token] = SamplePose(_pose(poses[row["ego_pose_token"]], f"{root / 'ego_pose.json'} {row['ego_pose_token']}"),
                                      str(lidar_path), _pose(calib, f"{root / 'calibrated_sensor.json'} {calib['token']}"))
    except KeyError as exc:
        raise DataFormatError(f"{root}: nuScenes tables lack a field or a referenced row ({exc})") from exc
    missing = sorted(sample_tokens - set(found))
    if missing:
        raise DataFormatError(f"{root / 'sample_data.json'}: no {LIDAR_CHANNEL} key-frame capture for sample(s) {missing[:3]}")
    return found
