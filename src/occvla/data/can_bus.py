"""The ego's current velocity and acceleration from the nuScenes CAN bus expansion, read with the
devkit's `NuScenesCanBus` (`<dataroot>/can_bus/<scene>_pose.json`, 50 Hz pose messages).

Why: the ego_pose table starts at a scene's first key frame, so a velocity differenced from poses is
unknown (zero) there and acceleration on the first two key frames; a planner that extrapolates the
current speed then errs by metres. nuScenes users (UniAD, VAD, BEVFormer) read the speed from the CAN
bus instead, which the synthetic world writes too (sim/can_bus.py), burn-in included.

A key frame's velocity / acceleration are the `vel` / `accel` (x forward, y left; ego frame, as
prepare's records are) of the pose message nearest its ego pose's timestamp, if one lies within
`MATCH_TOLERANCE_US`. The message's own ego frame is taken as the key frame's: 25 ms apart at most,
the frames turn by a hundredth of a radian at a 0.5 rad/s yaw rate.

Where the CAN bus cannot say, the frame keeps its pose-differenced ego state and the reason is counted
(summary.json's `ego_state_fallback`): no `can_bus` folder, a scene the devkit blacklists (nuScenes
logs without CAN data: the devkit refuses them), a name the devkit cannot look up (not scene-NNNN), no
pose file for the scene, or no message within the tolerance of a key frame (a gap). A file that is
there but malformed (not JSON, not a list, a message without a field, a non-finite number, a utime
that does not increase) is a DataFormatError naming the file, the message and the field.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.data.devkit import NuScenesCanBus
from occvla.data.errors import DataFormatError

CAN_BUS_DIRNAME = "can_bus"
POSE_MESSAGE = "pose"
POSE_FIELDS = ("utime", "pos", "orientation", "vel", "accel", "rotation_rate")
VECTOR_LENGTHS = {"pos": 3, "orientation": 4, "vel": 3, "accel": 3, "rotation_rate": 3}
# 2.5 periods of the 50 Hz pose message: a complete file has one within 10 ms of any time it covers.
MATCH_TOLERANCE_US = 50_000
SCENE_NAME = re.compile(r"^scene-\d{4}$")  # the only names NuScenesCanBus.get_messages accepts

# Why a frame's ego state came from the poses (summary.json's ego_state_fallback keys).
NO_CAN_BUS_DIR = "no_can_bus_dir"
BLACKLISTED = "can_bus_blacklisted"
UNNAMED = "scene_name_not_scene_NNNN"
NO_POSE_FILE = "no_pose_file"
GAP = "no_message_within_tolerance"


@dataclass(frozen=True)
class EgoState:
    velocity_2: np.ndarray  # m/s, ego frame
    acceleration_2: np.ndarray  # m/s^2, ego frame


@dataclass(frozen=True)
class ScenePoseMessages:
    """One scene's pose messages as arrays (M messages, time order)."""

    path: Path
    utime_M: np.ndarray  # int64
    vel_M3: np.ndarray
    accel_M3: np.ndarray

    def state_at(self, timestamp_us: int) -> EgoState | None:
        """The nearest message's ego state, or None when none lies within MATCH_TOLERANCE_US."""
        i = int(np.searchsorted(self.utime_M, timestamp_us))
        best = min((j for j in (i - 1, i) if 0 <= j < len(self.utime_M)),
                   key=lambda j: abs(int(self.utime_M[j]) - timestamp_us))
        if abs(int(self.utime_M[best]) - timestamp_us) > MATCH_TOLERANCE_US:
            return None
        return EgoState(self.vel_M3[best, :2].copy(), self.accel_M3[best, :2].copy())


class CanBusReader:
    """The CAN bus expansion of a dataroot, if it has one; `scene(name)` gives a scene's messages or
    the reason it has none."""

    def __init__(self, dataroot: Path):
        self.folder = Path(dataroot) / CAN_BUS_DIRNAME
        # NuScenesCanBus refuses a dataroot without the folder: a dataset without the expansion
        self.devkit = NuScenesCanBus(dataroot=str(dataroot)) if self.folder.is_dir() else None

    def scene(self, scene_name: str) -> ScenePoseMessages | str:
        if self.devkit is None:
            return NO_CAN_BUS_DIR
        if not SCENE_NAME.match(scene_name):
            return UNNAMED
        if int(scene_name[-4:]) in self.devkit.can_blacklist:
            return BLACKLISTED
        path = self.folder / f"{scene_name}_{POSE_MESSAGE}.json"
        if not path.is_file():
            return NO_POSE_FILE
        try:
            messages = self.devkit.get_messages(scene_name, POSE_MESSAGE, print_warnings=False)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataFormatError(f"{path}: CAN bus pose file of {scene_name} is not readable JSON ({exc})") from exc
        except AssertionError as exc:  # the devkit's check that the file holds a list or a dict
            raise DataFormatError(f"{path}: CAN bus pose file of {scene_name} must hold a list of messages") from exc
        return parse_pose_messages(path, scene_name, messages)


def parse_pose_messages(path: Path, scene_name: str, messages) -> ScenePoseMessages:
    """Checked arrays of a pose file's messages; a DataFormatError names the file, message and field."""
    where = f"{path}: CAN bus pose file of {scene_name}"
    if not isinstance(messages, list):
        raise DataFormatError(f"{where} must hold a list of messages, got a {type(messages).__name__}")
    if not messages:
        raise DataFormatError(f"{where} holds no messages")
    utimes, vel, accel = [], [], []
    for i, m in enumerate(messages):
        if not isinstance(m, dict):
            raise DataFormatError(f"{where}: message [{i}] is a {type(m).__name__}, not an object")
        missing = [k for k in POSE_FIELDS if k not in m]
        if missing:
            raise DataFormatError(f"{where}: message [{i}] has no field(s) {', '.join(map(repr, missing))}")
        utime = m["utime"]
        if isinstance(utime, bool) or not isinstance(utime, int):
            raise DataFormatError(f"{where}: message [{i}] field 'utime' must be an integer (microseconds), "
                                  f"got {utime!r}")
        for key, n in VECTOR_LENGTHS.items():
            value = m[key]
            if (not isinstance(value, list) or len(value) != n
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
                raise DataFormatError(f"{where}: message [{i}] field {key!r} must be a list of {n} numbers, "
                                      f"got {str(value)[:80]}")
            if not all(math.isfinite(v) for v in value):
                raise DataFormatError(f"{where}: message [{i}] field {key!r} holds a non-finite number {value}")
        if utimes and utime <= utimes[-1]:
            raise DataFormatError(f"{where}: message [{i}] field 'utime' {utime} is not later than message "
                                  f"[{i - 1}]'s {utimes[-1]} (messages must be in increasing time)")
        utimes.append(utime)
        vel.append(m["vel"])
        accel.append(m["accel"])
    return ScenePoseMessages(path, np.asarray(utimes, dtype=np.int64), np.asarray(vel, dtype=np.float64),
                             np.asarray(accel, dtype=np.float64))
