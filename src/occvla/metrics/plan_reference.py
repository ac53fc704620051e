"""The reference a plan gives the tracker: where along the plan's path the car should be at each 10 Hz
step, and how fast and how hard it should be accelerating there.

The path is the polyline from the current pose through the plan's waypoints (pure pursuit, with its
lookahead of 2 m and more, rounds its corners; a spline of the positions instead rings past a 1 m
lateral offset and fails comfort); past the plan's end it continues along the circle through the last
three waypoints, so that a steady turn is not unwound over the plan's last second.

The distance along the path over time, s(t), passes through the waypoints' distances at their 0.5 s
key times and starts at the car's current speed. It is a cubic spline: s, the speed s' and the
acceleration s'' are continuous, so a plan of constant acceleration asks for constant acceleration.
Interpolating the waypoints linearly instead makes the reference speed constant within each 0.5 s and
step at every waypoint; the tracker then drove a burst of acceleration after each one, whatever the
plan, and NAVSIM's extended comfort (the RMS difference of jerk between consecutive plans, bound
0.5 m/s^3) measured those bursts rather than the plans (the logged ego's EC was 0.28 in world 1).

A spline can overshoot where the plan slows to a stop: s' would go negative, i.e. ask the car to
reverse along the path. There the profile is a monotone cubic Hermite instead (Fritsch & Carlson 1980:
speed and position continuous, s' >= 0; the acceleration may step at the waypoints), since a car that
stops does not back up to its stopping point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline, CubicSpline, PPoly

from occvla.constants import KEYFRAME_DT_S

TRACK_DT_S = 0.1  # NAVSIM simulates a proposal at 10 Hz (the tracker's step; defined here, below it)
MONOTONE_SLOPE_LIMIT = 3.0  # Fritsch & Carlson: a knot's slope at most 3x its neighbouring secants keeps a cubic monotone
REVERSE_TOLERANCE_MPS = 1e-6  # below this negative speed the spline counts as reversing
SAMPLES_PER_KNOT_INTERVAL = 50  # where s' is checked for sign (a quadratic per interval: 50 points are plenty)
REPEATED_WAYPOINT_M = 1e-3  # a waypoint this close to the previous one adds no path (the plan stands there)


@dataclass(frozen=True)
class PlanReference:
    """The reference at the tracker's 10 Hz steps from t = 0 (the current pose) to the plan's horizon:
    path point (T, 2), distance along the path s (T,), speed s' (T,) and acceleration s'' (T,); the
    path's end point, heading (rad) and signed curvature (1/m), along which it continues past its end;
    `monotone` says whether the stop-safe Hermite profile replaced the spline."""

    t_s: np.ndarray
    path_T2: np.ndarray
    along_T: np.ndarray
    speed_T: np.ndarray
    accel_T: np.ndarray
    end_xy: np.ndarray
    end_heading_rad: float
    end_curvature_per_m: float
    monotone: bool

    def beyond_end(self, distance_m: float) -> np.ndarray:
        """The point `distance_m` past the path's end along the circle of its end curvature."""
        heading, kappa = self.end_heading_rad, self.end_curvature_per_m
        if abs(kappa * distance_m) < 1e-6:
            return self.end_xy + distance_m * np.array([np.cos(heading), np.sin(heading)])
        turned = heading + kappa * distance_m
        return self.end_xy + np.array([np.sin(turned) - np.sin(heading), np.cos(heading) - np.cos(turned)]) / kappa


def plan_reference(plan_T2: np.ndarray, speed_mps: float) -> PlanReference:
    """`plan_T2`: the waypoints at 0.5 s, 1.0 s, ... in the frame of the current pose (metres);
    `speed_mps`: the car's current speed, the profile's starting slope."""
    plan = np.asarray(plan_T2, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or len(plan) == 0 or not np.isfinite(plan).all():
        raise ValueError(f"a plan is (waypoints >= 1, 2) finite metres, got shape {plan.shape}")
    if not np.isfinite(speed_mps) or speed_mps < 0:
        raise ValueError(f"speed_mps must be finite and >= 0, got {speed_mps}")
    knots = np.vstack([[0.0, 0.0], plan])
    knots_t = np.arange(len(knots)) * KEYFRAME_DT_S
    knots_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(knots, axis=0), axis=1))])
    profile, monotone = _distance_profile(knots_t, knots_s, float(speed_mps))
    t = np.arange(0.0, knots_t[-1] + 1e-9, TRACK_DT_S)
    # clipped: the spline meets the last knot's distance only up to rounding
    along = np.clip(profile(t), 0.0, knots_s[-1])
    moves = np.concatenate([[True], np.diff(knots_s) > REPEATED_WAYPOINT_M])
    if moves.sum() < 2:  # the plan stands at the current pose: the path is the line ahead of it
        return PlanReference(t, np.zeros((len(t), 2)), along, np.maximum(profile(t, 1), 0.0), profile(t, 2),
                             np.zeros(2), 0.0, 0.0, monotone)
    points = knots[moves]
    path = np.stack([np.interp(along, knots_s, knots[:, 0]), np.interp(along, knots_s, knots[:, 1])], axis=1)
    last = points[-1] - points[-2]
    return PlanReference(t, path, along, np.maximum(profile(t, 1), 0.0), profile(t, 2), points[-1],
                         float(np.arctan2(last[1], last[0])), _end_curvature(points), monotone)


def _end_curvature(points: np.ndarray) -> float:
    """Signed curvature of the circle through the path's last three distinct points (0 with two)."""
    if len(points) < 3:
        return 0.0
    a, b, c = points[-3], points[-2], points[-1]
    cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    sides = np.linalg.norm(b - a) * np.linalg.norm(c - b) * np.linalg.norm(c - a)
    return float(2 * cross / sides) if sides > 0 else 0.0


def _distance_profile(knots_t: np.ndarray, knots_s: np.ndarray, speed_mps: float) -> tuple[PPoly, bool]:
    # not-a-knot at the end rather than natural (s'' = 0): a plan still braking at its horizon keeps
    # braking there, and any plan of constant acceleration (a quadratic s) is reproduced exactly
    end = "not-a-knot" if len(knots_t) >= 4 else "natural"
    spline = CubicSpline(knots_t, knots_s, bc_type=((1, speed_mps), end))
    dense_t = np.linspace(knots_t[0], knots_t[-1], SAMPLES_PER_KNOT_INTERVAL * (len(knots_t) - 1) + 1)
    if spline(dense_t, 1).min() >= -REVERSE_TOLERANCE_MPS:
        return spline, False
    return CubicHermiteSpline(knots_t, knots_s, _monotone_slopes(knots_t, knots_s, speed_mps)), True


def _monotone_slopes(knots_t: np.ndarray, knots_s: np.ndarray, speed_mps: float) -> np.ndarray:
    """Fritsch-Carlson knot speeds for a non-decreasing s: the weighted harmonic mean of the two
    neighbouring secants inside (0 where either is 0: the car stands there), the current speed at the
    start and the last secant at the end, each capped at 3x its neighbouring secants."""
    h = np.diff(knots_t)
    secant = np.diff(knots_s) / h
    slopes = np.zeros(len(knots_t))
    slopes[0], slopes[-1] = speed_mps, secant[-1]
    for i in range(1, len(knots_t) - 1):
        left, right = secant[i - 1], secant[i]
        if left > 0 and right > 0:
            w_left, w_right = 2 * h[i] + h[i - 1], h[i] + 2 * h[i - 1]
            slopes[i] = (w_left + w_right) / (w_left / left + w_right / right)
    cap = np.full(len(knots_t), np.inf)
    cap[:-1] = MONOTONE_SLOPE_LIMIT * secant
    cap[1:] = np.minimum(cap[1:], MONOTONE_SLOPE_LIMIT * secant)
    return np.minimum(slopes, cap)
