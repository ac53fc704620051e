"""The two PDM sub-scores that read the lanes (NAVSIM v2, `pdm_scorer.py` there): driving-direction
compliance (DDC) and lane keeping (LK). Pure functions over typed inputs, in the plan's frame.

A lane "agrees" with the route where its direction at the ego's position is within 60 degrees of the
route's direction there, and "opposes" it where it is within 60 degrees of the reverse; the crossing
road's lanes, perpendicular to a straight route, do neither. NAVSIM asks "is the ego's centre in an
on-route lane"; the synthetic world and nuScenes give lanes with directions rather than a route's
lane ids, so here the on-route lanes are the agreeing ones, and oncoming traffic is a centre inside an
opposing lane and inside no agreeing one (a shoulder, in no lane, is DAC's business, not DDC's).

- DDC {0, 1/2, 1}: the distance driven in oncoming lanes within any 1 s window of the horizon
  (intersections excepted) under 2 m scores 1, under 6 m 1/2, else 0 (NAVSIM's thresholds).
- LK {0, 1}: 0 when the ego's centre stays more than 0.5 m from every agreeing lane's centreline for
  2 s without a break (steps inside an intersection are skipped, neither counting nor breaking the
  run, as NAVSIM does). NAVSIM measures the deviation from the route's own centreline; here it is the
  nearest agreeing lane's, so a completed lane change is kept, while one that drags on 2 s is not.
A scene with no lanes (a source without a lane map) scores 1 on both: nothing to comply with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from shapely import LineString
from shapely.geometry.base import BaseGeometry

from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates

ALIGNED_COS = math.cos(math.radians(60.0))  # a lane within this of the route's direction agrees with it
DDC_WINDOW_S = 1.0  # NAVSIM's driving_direction_horizon
DDC_COMPLIANT_M = 2.0  # NAVSIM's driving_direction_compliance_threshold
DDC_VIOLATION_M = 6.0  # NAVSIM's driving_direction_violation_threshold
LK_DEVIATION_M = 0.5  # NAVSIM v2's lane_keeping_deviation_limit
LK_WINDOW_S = 2.0  # NAVSIM v2's lane_keeping_horizon_window


@dataclass(frozen=True, eq=False)
class ScoredLane:
    """One lane: its centreline (N >= 2, 2) in its driving direction, in the plan's frame, and width."""

    centerline_xy: np.ndarray
    width_m: float

    def __post_init__(self) -> None:
        line = np.asarray(self.centerline_xy, dtype=np.float64)
        if line.ndim != 2 or line.shape[1] != 2 or len(line) < 2 or not np.isfinite(line).all():
            raise ValueError(f"a lane's centreline is (N >= 2, 2) finite metres, got shape {line.shape}")
        if not self.width_m > 0:
            raise ValueError(f"a lane's width must be positive, got {self.width_m}")

    @cached_property
    def polygon(self) -> BaseGeometry:
        return LineString(self.centerline_xy).buffer(self.width_m / 2, cap_style="flat")


def polyline_tangent_and_distance(polyline_N2: np.ndarray, points_P2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit direction (P, 2) of the polyline's segment nearest each point, the distance (P,) to it);
    zero-length segments (a standing ego's repeated poses) are dropped first."""
    line = np.asarray(polyline_N2, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6])
    line = line[keep]
    if len(line) < 2:
        raise ValueError("a polyline needs two distinct points to have a direction")
    start, seg = line[:-1], np.diff(line, axis=0)  # (S, 2)
    seg_len2 = np.einsum("ij,ij->i", seg, seg)
    rel = points_P2[:, None, :] - start[None, :, :]  # (P, S, 2)
    u = np.clip(np.einsum("psj,sj->ps", rel, seg) / seg_len2, 0.0, 1.0)
    gap = np.linalg.norm(rel - u[..., None] * seg[None], axis=2)  # (P, S)
    nearest = np.argmin(gap, axis=1)
    tangent = seg[nearest] / np.sqrt(seg_len2[nearest])[:, None]
    return tangent, gap[np.arange(len(points_P2)), nearest]


def _in_intersection(xy_T2: np.ndarray, intersection: BaseGeometry | None) -> np.ndarray:
    if intersection is None:
        return np.zeros(len(xy_T2), dtype=bool)
    return shapely.contains_xy(intersection, xy_T2[:, 0], xy_T2[:, 1])


def _alignment(xy_T2: np.ndarray, lanes: tuple[ScoredLane, ...], route_xy: np.ndarray) -> np.ndarray:
    """(lanes, T) cosine between each lane's direction and the route's, at the ego's positions."""
    route_dir, _ = polyline_tangent_and_distance(route_xy, xy_T2)
    return np.stack([np.einsum("ij,ij->i", polyline_tangent_and_distance(lane.centerline_xy, xy_T2)[0], route_dir)
                     for lane in lanes])


def oncoming_mask(xy_T2: np.ndarray, lanes: tuple[ScoredLane, ...], route_xy: np.ndarray) -> np.ndarray:
    """(T,) whether the ego's centre is in oncoming traffic: inside an opposing lane and no agreeing one."""
    cos = _alignment(xy_T2, lanes, route_xy)
    inside = np.stack([shapely.contains_xy(lane.polygon, xy_T2[:, 0], xy_T2[:, 1]) for lane in lanes])
    return (inside & (cos <= -ALIGNED_COS)).any(axis=0) & ~(inside & (cos >= ALIGNED_COS)).any(axis=0)


def driving_direction_compliance(states: TrackedStates, lanes: tuple[ScoredLane, ...], route_xy: np.ndarray,
                                 intersection: BaseGeometry | None = None) -> float:
    if not lanes:
        return 1.0
    xy = states.xy_T2
    oncoming = oncoming_mask(xy, lanes, route_xy) & ~_in_intersection(xy, intersection)
    step_m = np.concatenate([[0.0], np.linalg.norm(np.diff(xy, axis=0), axis=1)]) * oncoming
    window = int(round(DDC_WINDOW_S / TRACK_DT_S))
    worst_m = max(float(step_m[max(0, k - window) : k + 1].sum()) for k in range(len(step_m)))
    if worst_m < DDC_COMPLIANT_M:
        return 1.0
    return 0.5 if worst_m < DDC_VIOLATION_M else 0.0


def lane_keeping(states: TrackedStates, lanes: tuple[ScoredLane, ...], route_xy: np.ndarray,
                 intersection: BaseGeometry | None = None) -> float:
    if not lanes:
        return 1.0
    xy = states.xy_T2
    agrees = _alignment(xy, lanes, route_xy) >= ALIGNED_COS  # (lanes, T)
    distance = np.stack([polyline_tangent_and_distance(lane.centerline_xy, xy)[1] for lane in lanes])
    deviation = np.where(agrees, distance, np.inf).min(axis=0)
    skipped = _in_intersection(xy, intersection) | ~agrees.any(axis=0)  # no lane of the route's direction here
    needed = math.ceil(LK_WINDOW_S / TRACK_DT_S - 1e-9)
    run = 0
    for k in range(len(xy)):
        if skipped[k]:
            continue
        run = run + 1 if deviation[k] > LK_DEVIATION_M else 0
        if run >= needed:
            return 0.0
    return 1.0
