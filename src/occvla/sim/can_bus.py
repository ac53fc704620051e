"""The nuScenes CAN bus expansion of a synthetic scene, as the devkit's `NuScenesCanBus` reads it:
`<dataroot>/can_bus/<scene>_pose.json` and `<scene>_vehicle_monitor.json`, each a JSON list of
messages in time order.

nuScenes-users take the ego's current speed from these files (the ego_pose table starts at the first
key frame, so a speed differenced from it is unknown there). The causal world's ego is mid-drive at
its first key frame (a burn-in runs before it), and the messages cover that burn-in too: from the
start of the ego's drive (2-20 s before the first key frame in version 2; at it in version 1) through
the last key frame.

pose, at 50 Hz (every 20 ms; key frames fall exactly on a message), the devkit's fields:
  utime          microseconds, on the ego_pose table's clock
  pos            (x, y, z) global metres, the ego_pose table's frame (z = 0: a flat world)
  orientation    (w, x, y, z) quaternion of the ego's yaw, as ego_pose's rotation
  vel            ego frame (x forward, y left, z up), m/s: (speed, 0, 0), the ego drives along its heading
  accel          ego frame, m/s^2: (longitudinal, centripetal = speed * yaw rate, 0); gravity left out
  rotation_rate  ego frame, rad/s: (0, 0, yaw rate)
The simulator steps at 2 Hz with a constant acceleration within each step, so the 50 Hz messages are
that motion sampled, not interpolated speeds: the speed moves linearly within a step (stopping at 0),
and the pose moves along the straight line between the step's poses (yaw likewise) by the distance
that speed covers. At every step, so at every key frame, pos / orientation are the simulator's pose
(the ego_pose table's, to its 6 decimals); the sweeps' ego poses, interpolated linearly in time,
differ from a message at the same time by at most a * dt^2 / 8 (5 cm at 1.5 m/s^2).

vehicle_monitor, at 2 Hz (every simulator step): utime, vehicle_speed (km/h), yaw_rate (deg/s) and
gear_position (7, driving). The real file's other fields (battery, brake pressure, pedal positions,
steering, wheel rpm, turn signals) are not written: the simulator has no value for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from occvla.constants import KEYFRAME_DT_S
from occvla.core.geometry import wrap_angle
from occvla.sim import nuscenes_tables as nt
from occvla.sim.rig import yaw_quaternion
from occvla.sim.scene_sim import EgoTrack

CAN_BUS_DIR = "can_bus"  # under the nuScenes dataroot, where NuScenesCanBus(dataroot) looks
POSE_MESSAGE = "pose"
VEHICLE_MONITOR_MESSAGE = "vehicle_monitor"
POSE_PERIOD_US = 20_000  # 50 Hz, the real pose message's rate
STEP_US = round(KEYFRAME_DT_S * 1_000_000)
GEAR_DRIVING = 7  # vehicle_monitor's gear_position while driving (0: parked)
MPS_TO_KMH = 3.6
assert STEP_US == nt.FRAME_US and STEP_US % POSE_PERIOD_US == 0  # every key frame has its own message


def message_filename(scene_name: str, message: str) -> str:
    """The devkit's file name of one message type of a scene (NuScenesCanBus.get_messages)."""
    return f"{scene_name}_{message}.json"


@dataclass(frozen=True)
class _Motion:
    """The ego at one instant inside step k."""

    x: float
    y: float
    yaw: float
    speed: float
    accel: float  # longitudinal
    yaw_rate: float


def _motion(track: EgoTrack, k: int, tau_s: float) -> _Motion:
    """The ego tau_s into step k (tau_s in [0, dt); tau_s = 0 is the step's own pose, bit for bit)."""
    x0, y0, yaw0 = track.poses[k]
    v0, a = track.speeds[k], track.accels[k]
    if tau_s == 0.0 or k + 1 == len(track.poses):
        rate = 0.0
        if k + 1 < len(track.poses):
            rate = _yaw_per_metre(track, k) * v0
        return _Motion(x0, y0, yaw0, v0, a if v0 > 0 or a > 0 else 0.0, rate)
    stop_s = v0 / -a if a < 0 else math.inf  # the ego comes to rest inside the step (advance() in agents.py)
    t = min(tau_s, stop_s)
    travelled = v0 * t + 0.5 * a * t * t
    speed = max(v0 + a * t, 0.0) if tau_s < stop_s else 0.0
    step_len = _step_length(track, k)
    frac = travelled / step_len if step_len > 0 else 0.0
    x1, y1, yaw1 = track.poses[k + 1]
    dyaw = wrap_angle(yaw1 - yaw0)
    return _Motion(x0 + frac * (x1 - x0), y0 + frac * (y1 - y0), wrap_angle(yaw0 + frac * dyaw), speed,
                   a if tau_s < stop_s else 0.0, _yaw_per_metre(track, k) * speed)


def _step_length(track: EgoTrack, k: int) -> float:
    """The distance the ego's speed profile covers in step k (what the simulator advanced it by)."""
    v0, a, dt = track.speeds[k], track.accels[k], KEYFRAME_DT_S
    if v0 + a * dt >= 0:
        return v0 * dt + 0.5 * a * dt * dt
    return v0 * v0 / (2 * -a)


def _yaw_per_metre(track: EgoTrack, k: int) -> float:
    step_len = _step_length(track, k)
    if step_len <= 0:
        return 0.0
    return wrap_angle(track.poses[k + 1][2] - track.poses[k][2]) / step_len


def step_utime(scene_index: int, track: EgoTrack, k: int) -> int:
    """The clock time of simulator step k: key frame f is step first_frame_step + f."""
    return nt.frame_timestamp(scene_index, 0) + (k - track.first_frame_step) * STEP_US


def pose_messages(scene_index: int, track: EgoTrack, origin_xy: tuple[float, float]) -> list[dict]:
    """The 50 Hz pose messages from the drive's start through the last step (global frame: the scene's
    layout shifted by `origin_xy`, as the ego_pose table is)."""
    r = nt.table_float
    per_step = STEP_US // POSE_PERIOD_US
    out = []
    for k in range(len(track.poses)):
        sub_steps = per_step if k + 1 < len(track.poses) else 1  # the last step: its own instant only
        for j in range(sub_steps):
            m = _motion(track, k, j * POSE_PERIOD_US / 1_000_000)
            out.append({
                "utime": step_utime(scene_index, track, k) + j * POSE_PERIOD_US,
                "pos": [r(m.x + origin_xy[0]), r(m.y + origin_xy[1]), 0.0],
                "orientation": [r(v) for v in yaw_quaternion(m.yaw)],
                "vel": [r(m.speed), 0.0, 0.0],
                "accel": [r(m.accel), r(m.speed * m.yaw_rate), 0.0],
                "rotation_rate": [0.0, 0.0, r(m.yaw_rate)],
            })
    return out


def vehicle_monitor_messages(scene_index: int, track: EgoTrack) -> list[dict]:
    """The 2 Hz vehicle_monitor messages, one per simulator step."""
    r = nt.table_float
    out = []
    for k in range(len(track.poses)):
        m = _motion(track, k, 0.0)
        out.append({"utime": step_utime(scene_index, track, k), "vehicle_speed": r(m.speed * MPS_TO_KMH),
                    "yaw_rate": r(math.degrees(m.yaw_rate)), "gear_position": GEAR_DRIVING})
    return out
