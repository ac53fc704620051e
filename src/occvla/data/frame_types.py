"""The parts of a key frame that do not depend on where it was read from: a camera's calibration and an
annotated box, in the key frame's ego frame.

They live apart from `occvla.data.nuscenes_source` (the devkit reader that builds them) so that what
reads prepared records (the record format, the CoT builder, the dataset and everything that trains or
predicts on it) does not import the nuScenes devkit: a machine without it (the GPU machine) can train
from a split prepared elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CameraInfo:
    name: str
    path: str  # relative to the dataroot (sample_data.filename)
    width: int
    height: int
    intrinsic_33: tuple[tuple[float, ...], ...]
    sensor_to_ego_44: tuple[tuple[float, ...], ...]  # camera frame -> ego frame of this camera's capture


@dataclass(frozen=True)
class ObjectBox:
    """An annotated agent in the key frame's ego frame."""

    instance_token: str
    category: str  # nuScenes category name, e.g. "vehicle.car"
    detection_name: str | None  # nuScenes detection class (car, pedestrian, ...) or None
    attributes: tuple[str, ...]  # e.g. ("vehicle.moving",)
    center_xyz: tuple[float, float, float]
    size_lwh: tuple[float, float, float]  # length (x), width (y), height (z) in the box frame
    yaw: float  # radians, ego frame
    velocity_xy: tuple[float, float]  # m/s, ego frame; NaN where the devkit cannot estimate it
    num_lidar_pts: int
    visibility: int  # nuScenes visibility token: 1 (0-40 % visible in the images) .. 4 (80-100 %); 0 unknown
