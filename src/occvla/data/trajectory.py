"""Ego history / future / velocity / acceleration in the current key frame's ego frame.

Shape legend: K key frames of a scene, T time steps. History is the 4 key frames before the current
one (oldest first), the future the 6 after it; both come from real ego poses, never extrapolated.
Velocity is the backward difference over the last key-frame interval and acceleration the backward
difference of two such velocities, so neither looks into the future (the model is given them).

Every key frame has a window. Near a scene's start the missing history steps are zero and flagged
False in `history_valid_T` (UniAD's past-trajectory convention: zeros + a validity mask; VAD instead
extrapolates at constant velocity from the *next* pose, which would leak the future into an input).
Velocity needs one past key frame and acceleration two: where they are missing they are zero, which
`history_valid_T` also tells (velocity is valid iff its last step is, acceleration iff the last two
are). Near a scene's end the missing future steps are zero and flagged False in `future_valid_T`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS
from occvla.core.geometry import global_to_ego, quaternion_to_matrix
from occvla.data.errors import BadFrameError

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
    history_T2: np.ndarray  # float64 (HISTORY_STEPS, 2); zeros where invalid
    history_valid_T: np.ndarray  # bool (HISTORY_STEPS,): False before the scene's first key frame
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


def window_frames(index: int, num_frames: int) -> range:
    """The key frames whose poses the window of key frame `index` reads (history, current, future)."""
    return range(max(0, index - HISTORY_STEPS), min(num_frames - 1, index + FUTURE_STEPS) + 1)


def ego_window(poses: list[EgoPose], index: int, sample_tokens: list[str]) -> EgoWindow:
    """The history/future window of key frame `index`; every pose the window touches must be finite
    (a BadFrameError names the first bad one)."""
    for frame in window_frames(index, len(poses)):
        check_pose_finite(poses[frame], sample_tokens[index])
    current = poses[index]
    rotation = quaternion_to_matrix(current.rotation_wxyz)
    translation = np.asarray(current.translation, dtype=np.float64)

    def local_xy(frame: int) -> np.ndarray:
        return global_to_ego(np.asarray(poses[frame].translation)[None], rotation, translation)[0, :2]

    def interval_s(frame: int) -> float:
        dt = (poses[frame].timestamp_us - poses[frame - 1].timestamp_us) / US_PER_S
        if not dt > 0:
            raise BadFrameError(
                sample_tokens[index],
                f"ego_pose {poses[frame].token} is not later than ego_pose {poses[frame - 1].token} (dt = {dt} s)",
            )
        return dt

    def velocity_xy(frame: int) -> np.ndarray:
        return (local_xy(frame) - local_xy(frame - 1)) / interval_s(frame)

    history = np.zeros((HISTORY_STEPS, 2))
    history_valid = np.zeros(HISTORY_STEPS, dtype=bool)
    for step in range(HISTORY_STEPS):
        frame = index - HISTORY_STEPS + step
        if frame >= 0:
            history[step] = local_xy(frame)
            history_valid[step] = True
    future = np.zeros((FUTURE_STEPS, 2))
    valid = np.zeros(FUTURE_STEPS, dtype=bool)
    for step in range(FUTURE_STEPS):
        frame = index + 1 + step
        if frame < len(poses):
            future[step] = local_xy(frame)
            valid[step] = True
    velocity = velocity_xy(index) if index >= 1 else np.zeros(2)
    acceleration = np.zeros(2)
    if index >= MIN_PAST_FRAMES_FOR_ACCELERATION:
        acceleration = (velocity - velocity_xy(index - 1)) / interval_s(index)
    return EgoWindow(history, history_valid, future, valid, velocity, acceleration)
