"""Deterministic meta-action labeller: a trajectory's geometry -> (velocity, direction).

Pure functions on ego-frame waypoints (x forward, y left, metres, key frames 0.5 s apart). `prepare`
calls `label_future_meta_action` for the frame's meta action (the next 3 s) and
`past_meta_action_or_unknown` for the CoT's history (the past 2 s only, never the future; near a
scene's start the available past, and "unknown" with fewer than `MIN_PAST_STEPS_FOR_PAST_ACTION`).

How the direction is read (every threshold is a `LabellerConfig` field, measured against the
synthetic world's true intent, `tests/data/test_labeller.py`):
  1. stop       — the path is shorter than `stop_distance_m`;
  2. turn       — the heading at the window's end differs from its start by >= `turn_heading_deg`;
  3. lane change — the lateral displacement across the road is >= `lane_change_offset_m`.
Both thresholds of 1. and 2. are stated for the 3 s window and shrink in proportion for a shorter
one (the past 2 s: 1.0 m, 30 deg); the lane-change offset does not (see `_label`).
The road direction for 3. is not the ego's heading when the window starts or ends inside a lane
change (the ego is tilted by ~5-30 deg there, and 30 m ahead a 10 deg tilt already reads as 5 m
of "lateral offset"). A lane change is an S-curve between parallel lanes, so in the road frame all
its headings have one sign and one end of a 3 s window is aligned with the road (a lane change
takes less than the window). The labeller therefore tries both end headings as the road direction,
keeps those under which the headings never change sign, and of those takes the smaller
displacement (the other is inflated by the tilt). With `lanes`, the lateral move is measured
across the nearest lane's centreline instead (needed on curved roads; the synthetic roads are straight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occvla.config_validation import positive_number
from occvla.constants import KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction


@dataclass(frozen=True)
class LabellerConfig:
    # Velocity: mean acceleration over the window, estimated as (speed over the last step - speed
    # over the first step) / elapsed time. Related work thresholds acceleration over the future;
    # these values sit halfway between "2 of 6 steps" and "3 of 6 steps" spent accelerating at
    # 1.0 m/s^2 / braking at 1.5 m/s^2, the synthetic ego's magnitudes (majority = intent).
    accelerate_mps2: float = 0.45
    decelerate_mps2: float = 0.67
    # Turn: related work uses a 20 deg heading change; the synthetic world's truth is "the window
    # holds the turn's midpoint", i.e. >= half of a 90 deg turn, so the measured best is ~45 deg.
    turn_heading_deg: float = 45.0
    # Lane change: related work uses 1.5-2 m of lateral offset; one lane is 3.5 m and the truth is
    # "the lane boundary (half a lane) is crossed inside the window".
    lane_change_offset_m: float = 1.75
    # A lane change never turns the ego by more than this (the synthetic ego stays under ~20 deg);
    # a larger heading change below the turn threshold is the start or end of a turn, not a lane change.
    lane_change_max_heading_deg: float = 20.0
    # Stop: "barely moves" over the window.
    stop_distance_m: float = 1.5
    # Headings within this of the road direction count as aligned (chord noise).
    aligned_tolerance_deg: float = 1.5
    dt_s: float = KEYFRAME_DT_S

    def __post_init__(self) -> None:
        for name in ("accelerate_mps2", "decelerate_mps2", "turn_heading_deg", "lane_change_offset_m",
                     "stop_distance_m", "lane_change_max_heading_deg", "aligned_tolerance_deg", "dt_s"):
            positive_number("LabellerConfig", name, getattr(self, name))
        if self.turn_heading_deg >= 180:
            raise ValueError(f"LabellerConfig.turn_heading_deg must be < 180, got {self.turn_heading_deg}")


def _check_path(name: str, xy: np.ndarray, min_points: int) -> np.ndarray:
    arr = np.asarray(xy, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < min_points:
        raise ValueError(f"{name} must have shape (T >= {min_points}, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds non-finite values: {arr.tolist()}")
    return arr


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def _label(path_P2: np.ndarray, start_heading: float | None, end_heading: float | None,
           lane_offset: float | None, cfg: LabellerConfig, window_steps: int,
           outside_heading: float | None = None) -> MetaAction:
    """Core labeller on a path of P points (P - 1 steps of dt). Headings are known exactly at
    the end where the ego frame sits; the other end's heading comes from its last chord.
    `outside_heading`: direction of the chord just outside the window at the known end (from the
    current velocity), to tell whether the path bends there."""
    seg = np.diff(path_P2, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    travelled = float(seg_len.sum())
    # The thresholds are stated for the 3 s window; `scale` > 1 for a shorter one (1.5 for the past
    # 2 s, 6 / T for a T-step future at a scene's end). Quantities that grow with the window's length
    # (distance travelled, heading change at a steady turn rate) get their threshold divided by it.
    scale = window_steps / (len(path_P2) - 1)

    # velocity
    speed_first, speed_last = seg_len[0] / cfg.dt_s, seg_len[-1] / cfg.dt_s
    # one step cannot show a change of speed (the first step's speed is the only one)
    accel = (speed_last - speed_first) / (cfg.dt_s * (len(seg) - 1)) if len(seg) > 1 else 0.0
    if accel >= cfg.accelerate_mps2:
        velocity = VelocityAction.ACCELERATE
    elif accel <= -cfg.decelerate_mps2:
        velocity = VelocityAction.DECELERATE
    else:
        velocity = VelocityAction.MAINTAIN_SPEED

    if travelled < cfg.stop_distance_m / scale:
        return MetaAction(velocity, DirectionAction.STOP)
    moving = seg_len > 1e-3
    headings = np.arctan2(seg[:, 1], seg[:, 0])
    headings = headings[moving]
    h_start = start_heading if start_heading is not None else float(headings[0])
    h_end = end_heading if end_heading is not None else float(headings[-1])
    # how much the path bends at each end (the aligned end of a lane change is straight); at the
    # end with the known heading, the chord just outside the window (`outside_heading`) is compared
    inner_start = abs(float(_wrap(headings[1] - headings[0]))) if len(headings) > 1 else 0.0
    inner_end = abs(float(_wrap(headings[-1] - headings[-2]))) if len(headings) > 1 else 0.0
    if start_heading is not None:
        ref = outside_heading if outside_heading is not None else h_start
        start_curvature, end_curvature = abs(float(_wrap(headings[0] - ref))), inner_end
    else:
        ref = outside_heading if outside_heading is not None else h_end
        start_curvature, end_curvature = inner_start, abs(float(_wrap(ref - headings[-1])))
    turn = float(_wrap(h_end - h_start))
    # At a steady turn rate a shorter window turns proportionally less, so the turn threshold is
    # divided by `scale` (45 -> 30 deg over the past 2 s), as the stop distance is. Multiplied (the rule
    # before, 67.5 deg over 2 s) a steady 20-30 deg/s turn read "turn" over its next 3 s and "go straight"
    # over its past 2 s. Measured against the synthetic world (2 x 200 scenes, seeds 0 and 1; the past
    # 2 s judged by the world's own rule on its 4 steps, tests/data/test_labeller.py): past turn recall
    # 0/39 -> 33/39 and 0/30 -> 21/30 left, 20/85 -> 84/85 and 26/134 -> 131/134 right, for ~1 % of the
    # past straight frames (windows holding 30-45 deg of a turn but not its midpoint); full 3 s windows
    # (scale 1) are unchanged.
    if abs(turn) >= math.radians(cfg.turn_heading_deg) / scale:
        return MetaAction(velocity, DirectionAction.TURN_LEFT if turn > 0 else DirectionAction.TURN_RIGHT)

    # The lane-change heading ceiling bounds the ego's tilt, not a rate, so it is not divided: measured
    # on the same worlds (219 past lane changes, 13,200 past straight frames), divided by `scale`
    # (13.3 deg over 2 s) 72 past lane changes are read instead of 171, unscaled (20 deg) 156, for 11
    # more straight frames (a slow lane change's first chord is up to ~24 deg off, and the past's start
    # heading is a chord's). So it stays multiplied; from 2 s down it then equals or exceeds the turn
    # threshold (the check never fires there), and only 5-step windows see it between the two.
    if abs(turn) > math.radians(cfg.lane_change_max_heading_deg) * scale:
        return MetaAction(velocity, DirectionAction.GO_STRAIGHT)
    displacement = path_P2[-1] - path_P2[0]

    def lateral(theta: float) -> float:
        return float(-math.sin(theta) * displacement[0] + math.cos(theta) * displacement[1])

    if lane_offset is not None:
        offset = lane_offset
    else:
        tol = math.radians(cfg.aligned_tolerance_deg)
        every = np.concatenate([headings, [h_start, h_end]])
        candidates = []  # (curvature at that end, |offset|, offset)
        for theta, curvature in ((h_start, start_curvature), (h_end, end_curvature)):
            rel = _wrap(every - theta)
            if np.all(rel >= -tol) or np.all(rel <= tol):
                candidates.append((curvature, abs(lateral(theta)), lateral(theta)))
        if not candidates:
            candidates = [(0.0, abs(lateral(h_start)), lateral(h_start)), (0.0, abs(lateral(h_end)), lateral(h_end))]
        # the aligned end is the straight one (the other sits inside the S-curve); on a tie the
        # smaller displacement (the tilted frame inflates it)
        offset = min(candidates, key=lambda c: (round(c[0] / tol), c[1]))[2]
    # Not scaled: a window holding the lane-boundary crossing moves at least half a lane across
    # whatever its length, once it is longer than half a lane change (1.25 s). Measured: the threshold
    # divided by `scale` (1.17 m over 2 s) reads 20 more of the 219 past lane changes and 141 of the
    # 13,200 past straight frames (in-lane drift) as lane changes.
    if abs(offset) >= cfg.lane_change_offset_m:
        return MetaAction(velocity, DirectionAction.CHANGE_LANE_LEFT if offset > 0 else DirectionAction.CHANGE_LANE_RIGHT)
    return MetaAction(velocity, DirectionAction.GO_STRAIGHT)


def _signed_offset(polyline: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(distance, signed lateral offset, + left) of point p from a polyline's nearest segment.

    The distance (to the nearest point of the polyline, its ends included) picks the nearest lane.
    The offset is the lateral part only: beyond either end of the polyline (the foot clipped to its
    first or last point) it is the perpendicular distance to the end segment's line, not the distance
    to the end point, which holds the longitudinal gap too (an ego 5 m before a lane's first point,
    on its centreline, read as 5 m off it, and a straight drive into the lane as a lane change).
    Elsewhere it is the distance, signed (at an interior vertex the nearest point is the vertex)."""
    # repeated points (map polylines have them) dropped, so that the end segments have a direction
    distinct = polyline[np.concatenate([[True], np.any(polyline[1:] != polyline[:-1], axis=1)])]
    if len(distinct) >= 2:
        polyline = distinct
    best = (math.inf, 0.0)
    last = len(polyline) - 2
    for i, (a, b) in enumerate(zip(polyline[:-1], polyline[1:], strict=False)):
        ab = b - a
        ab2 = float(np.dot(ab, ab))
        u = float(np.dot(p - a, ab)) / max(ab2, 1e-9)
        t = float(np.clip(u, 0, 1))
        foot = a + t * ab
        d = float(np.linalg.norm(p - foot))
        if d < best[0]:
            cross = ab[0] * (p - a)[1] - ab[1] * (p - a)[0]
            if (i == 0 and u < 0) or (i == last and u > 1):  # (a zero-length segment has u = 0)
                best = (d, float(cross) / math.sqrt(ab2))  # past the polyline's end: across its line
            else:
                best = (d, math.copysign(d, cross) if d > 0 else 0.0)
    return best


def _lane_offset(lanes, start_xy: np.ndarray, end_xy: np.ndarray) -> float | None:
    """Lateral move between start and end measured across the lane the ego starts in (follows
    curved roads), or None without lanes."""
    best = None
    for lane in lanes or ():
        pts = np.asarray(lane["centerline_xy"], dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError(f"lane {lane.get('lane_id', '?')}: centerline_xy must be (N >= 2, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):  # a NaN point is never nearest: the lane would read as no move
            raise ValueError(f"lane {lane.get('lane_id', '?')}: centerline_xy holds non-finite values")
        d, off = _signed_offset(pts, start_xy)
        if best is None or d < best[0]:
            best = (d, off, pts)
    if best is None:
        return None
    return _signed_offset(best[2], end_xy)[1] - best[1]


FUTURE_WINDOW_STEPS = 6
MIN_SPEED_FOR_HEADING_MPS = 0.5  # below this a velocity's direction is noise


def label_future_meta_action(future_xy_T2: np.ndarray, velocity_xy: np.ndarray, config: LabellerConfig,
                             lanes: list[dict] | None = None) -> MetaAction:
    """Meta action over the future waypoints (T x 2, current ego frame; T = 6 for 3 s).

    `velocity_xy` (current velocity, ego frame) is checked but the speeds come from the waypoints,
    which cover exactly the window being labelled. `lanes`: optional lane dicts (synth_lanes.json
    form) with `centerline_xy` in the current ego frame; the lateral move is then measured across
    the lane nearest the ego (right on curved roads, where the map-free rule reads a curve of less
    than `lane_change_max_heading_deg` as a lane change).
    """
    future = _check_path("future_xy_T2", future_xy_T2, 1)
    _check_path("velocity_xy", np.asarray(velocity_xy, dtype=np.float64).reshape(1, 2), 1)
    path = np.vstack([np.zeros((1, 2)), future])
    road = _lane_offset(lanes, np.zeros(2), future[-1]) if lanes else None
    vel = np.asarray(velocity_xy, dtype=np.float64).reshape(2)
    outside = math.atan2(vel[1], vel[0]) if np.linalg.norm(vel) > MIN_SPEED_FOR_HEADING_MPS else None
    return _label(path, 0.0, None, road, config, FUTURE_WINDOW_STEPS, outside)


def label_past_meta_action(history_xy_T2: np.ndarray, velocity_xy: np.ndarray, config: LabellerConfig) -> MetaAction:
    """Meta action the ego executed over the past (history T x 2 oldest first, current ego frame,
    T = 4 for 2 s, the current position being the origin). Uses no future information; the stop
    distance and the turn heading are scaled down to the shorter window (see `_label`)."""
    history = _check_path("history_xy_T2", history_xy_T2, 2)
    _check_path("velocity_xy", np.asarray(velocity_xy, dtype=np.float64).reshape(1, 2), 1)
    path = np.vstack([history, np.zeros((1, 2))])
    return _label(path, None, 0.0, None, config, FUTURE_WINDOW_STEPS)


# One past step cannot show a change of speed (the velocity label compares two steps), so a frame
# with fewer past key frames has no past meta action: its prompt and CoT say "unknown".
MIN_PAST_STEPS_FOR_PAST_ACTION = 2


def past_meta_action_or_unknown(history_xy_T2: np.ndarray, history_valid_T: np.ndarray, velocity_xy: np.ndarray,
                                config: LabellerConfig) -> MetaAction | None:
    """`label_past_meta_action` on the valid (most recent) history steps, or None ("unknown") when
    fewer than `MIN_PAST_STEPS_FOR_PAST_ACTION` are valid (a scene's first key frames)."""
    valid = np.asarray(history_valid_T, dtype=bool)
    if int(valid.sum()) < MIN_PAST_STEPS_FOR_PAST_ACTION:
        return None
    return label_past_meta_action(np.asarray(history_xy_T2)[valid], velocity_xy, config)
