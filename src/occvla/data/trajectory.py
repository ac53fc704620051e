"""Ego history / future / velocity / acceleration in the current key frame's ego frame.

Shape legend: K key frames of a scene, T time steps. History is the 4 key frames before the current
one (oldest first), the future the 6 after it; both come from real ego poses, never extrapolated.
Velocity is the backward difference over the last key-frame interval and acceleration the backward
difference of two such velocities, so neither looks into the future (the model is given them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS
from occvla.data.errors import BadFrameError
from occvla.data.geometry import global_to_ego, quaternion_to_matrix

US_PER_S = 1e6
# Backward-difference acceleration needs two past intervals.
MIN_PAST_FRAMES_FOR_ACCELERATION = 2


@dataclass(frozen=True)
class EgoPose:
    token: str  # nuScenes ego_pose token
    timestamp_us: int
    translation: tuple[float, float, float]  # global, metres
    rotation_wxyz: tuple[float, float, float, float]


@dataclass(frozen=True)
class EgoWindow:
    history_T2: np.ndarray  # float64 (HISTORY_STEPS, 2)
    future_T2: np.ndarray  # float64 (FUTURE_STEPS, 2); zeros where invalid
    future_valid_T: np.ndarray  # bool (FUTURE_STEPS,)
    velocity_2: np.ndarray  # m/s, current ego frame
    acceleration_2: np.ndarray  # m/s^2, current ego frame


def check_pose_finite(pose: EgoPose, sample_token: str) -> None:
    values = (*pose.translation, *pose.rotation_wxyz)
    if not all(math.isfinite(float(v)) for v in values):
        raise BadFrameError(
            sample_token, f"ego_pose {pose.token} has non-finite translation/rotation {list(values)}"
        )
    if not any(float(v) != 0.0 for v in pose.rotation_wxyz):
        raise BadFrameError(sample_token, f"ego_pose {pose.token} has an all-zero rotation quaternion")


def frames_with_window(num_frames: int, min_future_steps: int) -> range:
    """Indices of the key frames of a K-frame scene that have the full history and at least
    `min_future_steps` future key frames."""
    return range(HISTORY_STEPS, max(HISTORY_STEPS, num_frames - min_future_steps))


def ego_window(poses: list[EgoPose], index: int, sample_tokens: list[str]) -> EgoWindow:
    """The history/future window of key frame `index`; every pose the window touches must be finite
    (a BadFrameError names the first bad one)."""
    if index < HISTORY_STEPS:
        raise BadFrameError(sample_tokens[index], f"key frame {index} has fewer than {HISTORY_STEPS} past frames")
    last = min(len(poses) - 1, index + FUTURE_STEPS)
    for pose in poses[index - HISTORY_STEPS : last + 1]:
        check_pose_finite(pose, sample_tokens[index])
    current = poses[index]
    rotation = quaternion_to_matrix(current.rotation_wxyz)
    translation = np.asarray(current.translation, dtype=np.float64)

    def local_xy(frame: int) -> np.ndarray:
        return global_to_ego(np.asarray(poses[frame].translation)[None], rotation, translation)[0, :2]

    def velocity_xy(frame: int) -> np.ndarray:
        dt = (poses[frame].timestamp_us - poses[frame - 1].timestamp_us) / US_PER_S
        if not dt > 0:
            raise BadFrameError(
                sample_tokens[index],
                f"ego_pose {poses[frame].token} is not later than ego_pose {poses[frame - 1].token} (dt = {dt} s)",
            )
        return (local_xy(frame) - local_xy(frame - 1)) / dt

    history = np.stack([local_xy(f) for f in range(index - HISTORY_STEPS, index)])
    future = np.zeros((FUTURE_STEPS, 2))
    valid = np.zeros(FUTURE_STEPS, dtype=bool)
    for step in range(FUTURE_STEPS):
        frame = index + 1 + step
        if frame < len(poses):
            future[step] = local_xy(frame)
            valid[step] = True
    velocity = velocity_xy(index)
    previous_velocity = velocity_xy(index - 1)
    dt = (poses[index].timestamp_us - poses[index - 1].timestamp_us) / US_PER_S
    acceleration = (velocity - previous_velocity) / dt
    return EgoWindow(history, future, valid, velocity, acceleration)
