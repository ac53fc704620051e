"""A planned trajectory as a car would drive it: the plan's poses are targets for a kinematic bicycle
model with a simple controller, simulated at 10 Hz (NAVSIM scores a plan this way, not by teleporting
the ego from pose to pose: an infeasible plan shows up as the path the car can actually follow).

The plan is the model's 6 waypoints at 0.5 s in the ego frame of the current pose; `plan_reference`
turns it into a reference (the polyline path, continued along its end curvature, and a cubic
distance-along-time profile that starts at the current speed), tracked by pure pursuit on the path plus a controller of the distance along it
(the reference acceleration fed forward, a critically damped correction of speed and distance errors),
within a car's steering and acceleration limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occvla.metrics.plan_reference import TRACK_DT_S, PlanReference, plan_reference

WHEELBASE_M = 2.588  # nuScenes' Renault Zoe
MAX_STEER_RAD = math.radians(35.0)
MAX_ACCEL_MPS2 = 3.0
MAX_DECEL_MPS2 = 6.0
SPEED_TIME_CONSTANT_S = 0.25  # critically damped with POSITION_GAIN_PER_S2: omega = 2 rad/s
POSITION_GAIN_PER_S2 = 4.0  # omega^2: pulls on the distance error
LOOKAHEAD_BASE_M = 2.0  # pure pursuit: look this far ahead plus LOOKAHEAD_TIME_S x speed
LOOKAHEAD_TIME_S = 0.6


@dataclass(frozen=True)
class TrackedStates:
    """The simulated ego at 10 Hz from t = 0 (the current pose) to the plan's horizon, in the frame the
    plan was given in: position (T, 2), heading, speed, longitudinal and lateral acceleration."""

    t_s: np.ndarray
    xy_T2: np.ndarray
    yaw_T: np.ndarray
    speed_T: np.ndarray
    accel_lon_T: np.ndarray
    accel_lat_T: np.ndarray


def track_plan(plan_T2: np.ndarray, speed_mps: float) -> TrackedStates:
    """Drive the plan with the bicycle model from the origin, heading 0, at the current speed."""
    reference = plan_reference(plan_T2, speed_mps)
    along_ref = reference.along_T
    n = len(reference.t_s)
    x = y = yaw = travelled = 0.0
    v = float(speed_mps)
    xy, yaws, speeds, accels = np.zeros((n, 2)), np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        xy[k], yaws[k], speeds[k] = (x, y), yaw, v
        if k == n - 1:
            break
        # longitudinal: the reference's own speed change over the step (fed forward: on the reference
        # the car stays on it), plus pulls on the speed and the distance it is off it (the plan's poses
        # are where the car should be), within the car's limits
        feedforward = (reference.speed_T[k + 1] - reference.speed_T[k]) / TRACK_DT_S
        error = along_ref[k] - travelled
        a = (feedforward + (reference.speed_T[k] - v) / SPEED_TIME_CONSTANT_S
             + POSITION_GAIN_PER_S2 * error)
        a = float(np.clip(a, -MAX_DECEL_MPS2, MAX_ACCEL_MPS2))
        steer = _pure_pursuit(reference, k, x, y, yaw, v)
        accels[k] = a
        v_next = max(v + a * TRACK_DT_S, 0.0)
        mean_v = (v + v_next) / 2
        yaw_rate = mean_v / WHEELBASE_M * math.tan(steer)
        x += mean_v * math.cos(yaw + yaw_rate * TRACK_DT_S / 2) * TRACK_DT_S
        y += mean_v * math.sin(yaw + yaw_rate * TRACK_DT_S / 2) * TRACK_DT_S
        yaw += yaw_rate * TRACK_DT_S
        travelled += mean_v * TRACK_DT_S
        v = v_next
    accels[-1] = accels[-2] if n > 1 else 0.0
    yaw_rate_T = np.gradient(np.unwrap(yaws), TRACK_DT_S) if n > 1 else np.zeros(n)
    t = np.arange(n) * TRACK_DT_S
    return TrackedStates(t, xy, yaws, speeds, accels, speeds * yaw_rate_T)


def _pure_pursuit(reference: PlanReference, k: int, x: float, y: float, yaw: float, v: float) -> float:
    """Steering towards the path point a speed-dependent distance ahead of the nearest one from step k."""
    lookahead = LOOKAHEAD_BASE_M + LOOKAHEAD_TIME_S * v
    remaining = reference.path_T2[k:]
    dist = np.hypot(remaining[:, 0] - x, remaining[:, 1] - y)
    ahead = np.nonzero(dist >= lookahead)[0]
    if len(ahead):
        tx, ty = remaining[ahead[0]]
    else:  # past the plan's end: aim along its continuation (aiming at the end point turns in on it;
        # a straight continuation would unwind a steady turn over the plan's last second)
        tx, ty = reference.beyond_end(max(lookahead - float(dist[-1]), 0.0))
    dx, dy = tx - x, ty - y
    if math.hypot(dx, dy) < 1e-3:
        return 0.0
    alpha = math.atan2(dy, dx) - yaw
    ld = max(math.hypot(dx, dy), 1e-3)
    return float(np.clip(math.atan2(2 * WHEELBASE_M * math.sin(alpha), ld), -MAX_STEER_RAD, MAX_STEER_RAD))
