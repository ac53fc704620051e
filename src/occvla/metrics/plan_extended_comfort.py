"""NAVSIM v2's two comfort terms beyond v1's C (`pdm_comfort_metrics.py` and `scene_aggregator.py` there):

- HC {0, 1}, history comfort: v1's comfort bounds checked on the ego's logged past followed by the
  tracked plan, so a plan that starts with a jolt against how the car was moving fails. Without a
  past (a scene's first frame) it is the plan's own comfort.
- EC {0, 1}, two-frame extended comfort: the plan tracked now against the plan tracked one key frame
  (0.5 s) earlier, over the time they share: the RMS difference of acceleration magnitude, jerk
  magnitude, yaw rate and yaw acceleration must stay under NAVSIM's thresholds. It needs two
  consecutive plans of the same policy; where the earlier one does not exist, EC is undefined (None)
  and EPDMS leaves out its weight, as NAVSIM does for frames without a predecessor.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates

# NAVSIM's extended-comfort thresholds (RMS of the frame-to-frame difference)
EC_MAX_ACCEL_RMS = 0.7  # m/s^2
EC_MAX_JERK_RMS = 0.5  # m/s^3
EC_MAX_YAW_RATE_RMS = 0.1  # rad/s
EC_MAX_YAW_ACCEL_RMS = 0.1  # rad/s^2
# NAVSIM's filter windows for these features (polynomial order 2 throughout)
EC_ACCEL_WINDOW = 8
EC_JERK_WINDOW = 15
EC_YAW_WINDOW = 5
EC_POLY_ORDER = 2


def history_comfort(states: TrackedStates, history: TrackedStates | None) -> float:
    """`history`: the logged past at the tracked rate, ending at t = 0 (the plan's first state, which
    is dropped from the history so that no instant appears twice)."""
    if history is None or len(history.t_s) < 2:
        return is_comfortable(states)
    past = slice(0, len(history.t_s) - 1)
    joined = TrackedStates(
        t_s=np.arange(len(history.t_s) - 1 + len(states.t_s)) * TRACK_DT_S,
        xy_T2=np.vstack([history.xy_T2[past], states.xy_T2]),
        yaw_T=np.concatenate([np.unwrap(history.yaw_T)[past], states.yaw_T]),
        speed_T=np.concatenate([history.speed_T[past], states.speed_T]),
        accel_lon_T=np.concatenate([history.accel_lon_T[past], states.accel_lon_T]),
        accel_lat_T=np.concatenate([history.accel_lat_T[past], states.accel_lat_T]),
    )
    return is_comfortable(joined)


def _features(states: TrackedStates, n: int) -> dict[str, np.ndarray]:
    def smooth(values, window, deriv=0):
        return savgol_filter(values, window_length=min(window, len(values)), polyorder=EC_POLY_ORDER, deriv=deriv,
                             delta=TRACK_DT_S)

    accel = smooth(np.hypot(states.accel_lon_T[:n], states.accel_lat_T[:n]), EC_ACCEL_WINDOW)
    yaw = np.unwrap(states.yaw_T[:n])
    return {"accel": accel, "jerk": smooth(accel, EC_JERK_WINDOW, deriv=1),
            "yaw_rate": smooth(yaw, EC_YAW_WINDOW, deriv=1), "yaw_accel": smooth(yaw, EC_YAW_WINDOW, deriv=2)}


def two_frame_extended_comfort(current: TrackedStates, previous: TrackedStates | None,
                               interval_s: float = 0.5) -> float | None:
    """EC of `current` against `previous`, the same policy's plan tracked `interval_s` earlier; None
    without a previous plan. The features are frame-invariant (magnitudes and yaw derivatives), so the
    two plans may be given in their own ego frames."""
    if previous is None:
        return None
    shift = int(round(interval_s / TRACK_DT_S))
    n = min(len(current.t_s) - shift, len(previous.t_s) - shift)
    if n <= EC_POLY_ORDER + 1:
        raise ValueError(f"plans of {len(current.t_s)} steps share too little time {interval_s} s apart")
    now = _features(current, n)
    before = _features(TrackedStates(previous.t_s[shift:], previous.xy_T2[shift:], previous.yaw_T[shift:],
                                     previous.speed_T[shift:], previous.accel_lon_T[shift:],
                                     previous.accel_lat_T[shift:]), n)

    def rms(key):
        return float(np.sqrt(np.mean((now[key] - before[key]) ** 2)))

    return float(rms("accel") <= EC_MAX_ACCEL_RMS and rms("jerk") <= EC_MAX_JERK_RMS
                 and rms("yaw_rate") <= EC_MAX_YAW_RATE_RMS and rms("yaw_accel") <= EC_MAX_YAW_ACCEL_RMS)
