"""NAVSIM's comfort check of a tracked plan (`pdm_comfort_metrics.py` there, itself nuPlan's): six
kinematic signals, each Savitzky-Golay filtered over the whole horizon, must stay inside fixed bounds
at every step; the plan is comfortable (1) only if all six do."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from occvla.metrics.plan_tracking import TrackedStates

# nuPlan's bounds, as NAVSIM uses them
MAX_ABS_MAG_JERK = 8.37  # m/s^3
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_LON_ACCEL = 2.40  # m/s^2
MIN_LON_ACCEL = -4.05  # m/s^2
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
ACCEL_WINDOW = 8  # the acceleration's own filter window (then the horizon's length for the checks)
POLY_ORDER = 2


@dataclass(frozen=True)
class ComfortSignals:
    """Each signal's value over time, after filtering, and whether it stayed in bounds."""

    lon_accel: np.ndarray
    lat_accel: np.ndarray
    jerk_magnitude: np.ndarray
    lon_jerk: np.ndarray
    yaw_accel: np.ndarray
    yaw_rate: np.ndarray

    def within_bounds(self) -> dict[str, bool]:
        def inside(values, lo, hi):
            return bool(np.all((values > lo) & (values < hi)))

        return {
            "lon_accel": inside(self.lon_accel, MIN_LON_ACCEL, MAX_LON_ACCEL),
            "lat_accel": inside(self.lat_accel, -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
            "jerk_magnitude": inside(self.jerk_magnitude, -MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK),
            "lon_jerk": inside(self.lon_jerk, -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
            "yaw_accel": inside(self.yaw_accel, -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
            "yaw_rate": inside(self.yaw_rate, -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
        }


def _smooth(values: np.ndarray, window: int, poly: int = POLY_ORDER, deriv: int = 0, dt: float = 1.0) -> np.ndarray:
    window = min(window, len(values))
    if window <= poly:
        raise ValueError(f"{len(values)} steps are too few to filter at polynomial order {poly}")
    return savgol_filter(values, window_length=window, polyorder=poly, deriv=deriv, delta=dt)


def comfort_signals(states: TrackedStates) -> ComfortSignals:
    n = len(states.t_s)
    dt = float(np.mean(np.diff(states.t_s)))
    lon = _smooth(_smooth(states.accel_lon_T, ACCEL_WINDOW), n)
    lat = _smooth(_smooth(states.accel_lat_T, ACCEL_WINDOW), n)
    magnitude = _smooth(np.hypot(states.accel_lon_T, states.accel_lat_T), ACCEL_WINDOW)
    yaw = np.unwrap(states.yaw_T)
    return ComfortSignals(
        lon_accel=lon,
        lat_accel=lat,
        jerk_magnitude=_smooth(magnitude, n, deriv=1, dt=dt),
        lon_jerk=_smooth(_smooth(states.accel_lon_T, ACCEL_WINDOW), n, deriv=1, dt=dt),
        yaw_accel=_smooth(yaw, n, poly=3, deriv=2, dt=dt),
        yaw_rate=_smooth(yaw, n, deriv=1, dt=dt),
    )


def is_comfortable(states: TrackedStates) -> float:
    """NAVSIM's C: 1.0 when every signal stays in its bounds over the horizon, else 0.0."""
    return float(all(comfort_signals(states).within_bounds().values()))
