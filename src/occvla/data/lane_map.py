"""Direction labels from the nuScenes HD map (map expansion), as the paper projects the future
trajectory onto lane-level lanes before it classifies the direction.

The map is read through the devkit's `NuScenesMap` (`<dataroot>/maps/expansion/<location>.json`):
lanes and lane connectors, their centre lines (`discretize_lanes` of the arcline paths) and
`connectivity`. For a key frame, the ego's current pose and its future key-frame poses (global,
with their true headings) are each matched to the nearest centre line that runs their way
(`LaneMatchConfig`). The direction then comes from the lane graph:
  - turn left / right: the future passes the midpoint of a lane connector whose heading changes by
    at least `connector_turn_deg` (its sign is the side) — the connector the ego is on, or one
    between two consecutive matched lanes — before the point where the trajectory rule reads its end
    heading (`turn_judged_before_end_steps`);
  - change lane left / right: two consecutive poses match lanes that the graph does not join (the
    second is not reached from the first, or from its predecessor — the other branch of a fork —, in
    `max_hops` successors, and they do not merge into one lane) but that run side by side (parallel, their
    centre lines `max_neighbour_offset_m` apart or less); the side is the new lane's;
  - go straight: otherwise (one lane, or its successors);
  - stop and the velocity stay the trajectory rule's (the map says nothing about speed).
Where a pose matches no lane, or two consecutive lanes are neither joined nor side by side, the
frame falls back to the trajectory rule (`labeller.label_future_meta_action`); `prepare` counts how
often, and why, in summary.json (`meta_direction_source`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.config_validation import fraction, positive_int, positive_number
from occvla.core.meta_action import DirectionAction, MetaAction
from occvla.data.devkit import NuScenesMap
from occvla.data.errors import DataFormatError
from occvla.data.safe_names import check_name

MAP_EXPANSION_DIR = "maps/expansion"
# Why a frame's direction came from where it did (summary.json `meta_direction_source`).
SOURCE_MAP = "hd_map"
SOURCE_NO_MAP = "trajectory_no_map"  # no map expansion for the scene's location
SOURCE_NO_LANE = "trajectory_no_lane_match"  # a pose near no lane running its way
SOURCE_GRAPH_GAP = "trajectory_lane_graph_gap"  # consecutive lanes neither joined nor side by side


@dataclass(frozen=True)
class LaneMatchConfig:
    # A pose belongs to a lane whose centre line passes within this distance (half a 3.5 m lane and
    # the ~0.5 m an ego sways), running within `match_heading_deg` of the ego's heading.
    match_radius_m: float = 2.5
    match_heading_deg: float = 45.0
    # A connector that turns the ego by this much is a turn (nuScenes' turn connectors: ~90 deg).
    connector_turn_deg: float = 45.0
    # Lanes side by side: parallel within this, centre lines at most this far apart (1-2 lanes).
    neighbour_heading_deg: float = 30.0
    max_neighbour_offset_m: float = 8.0
    max_hops: int = 3  # successors searched between two consecutive poses (lane, connector, lane)
    # Where a turn is judged: this many key-frame steps before the window's end, the point whose
    # heading the trajectory rule reads (its last chord's), so both rules label the same window.
    turn_judged_before_end_steps: float = 0.5
    resolution_m: float = 0.5  # centre-line discretisation

    def __post_init__(self) -> None:
        owner = "LaneMatchConfig"
        for name in ("match_radius_m", "match_heading_deg", "connector_turn_deg", "neighbour_heading_deg",
                     "max_neighbour_offset_m", "resolution_m"):
            positive_number(owner, name, getattr(self, name))
        fraction(owner, "turn_judged_before_end_steps", self.turn_judged_before_end_steps)
        positive_int(owner, "max_hops", self.max_hops)


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class _Lane:
    token: str
    poses_N3: np.ndarray  # x, y, yaw along the centre line
    s_N: np.ndarray  # arc length at each pose
    lo: np.ndarray  # bounding box (x, y) min / max
    hi: np.ndarray
    turn: DirectionAction | None  # a connector's turn, None for a lane or a straight connector


@dataclass(frozen=True)
class Match:
    lane: int  # index into LaneGraph.lanes
    point: int  # nearest centre-line pose


class LaneGraph:
    """The lanes and connectors of one map expansion, ready for matching."""

    def __init__(self, nusc_map, config: LaneMatchConfig = LaneMatchConfig()):
        self.config = config
        connectors = {r["token"] for r in nusc_map.lane_connector}
        tokens = [r["token"] for r in nusc_map.lane] + [r["token"] for r in nusc_map.lane_connector]
        tokens = [t for t in tokens if nusc_map.arcline_path_3.get(t)]  # a few real records have no centre line
        discrete = nusc_map.discretize_lanes(tokens, config.resolution_m)
        self.lanes: list[_Lane] = []
        for token in tokens:
            poses = np.asarray(discrete[token], dtype=np.float64).reshape(-1, 3)
            if len(poses) < 2:
                continue
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1))])
            turn = None
            if token in connectors:
                change = float(_wrap(poses[-1, 2] - poses[0, 2]))
                if abs(change) >= math.radians(config.connector_turn_deg):
                    turn = DirectionAction.TURN_LEFT if change > 0 else DirectionAction.TURN_RIGHT
            self.lanes.append(_Lane(token, poses, s, poses[:, :2].min(0), poses[:, :2].max(0), turn))
        self.index = {lane.token: i for i, lane in enumerate(self.lanes)}
        self.outgoing = [[self.index[t] for t in nusc_map.connectivity.get(lane.token, {}).get("outgoing", [])
                          if t in self.index] for lane in self.lanes]
        self.incoming: list[list[int]] = [[] for _ in self.lanes]
        for a, outs in enumerate(self.outgoing):
            for b in outs:
                self.incoming[b].append(a)
        self._lo = np.array([lane.lo for lane in self.lanes]).reshape(-1, 2)
        self._hi = np.array([lane.hi for lane in self.lanes]).reshape(-1, 2)

    @classmethod
    def load(cls, dataroot: Path, location: str, config: LaneMatchConfig = LaneMatchConfig()) -> LaneGraph:
        check_name(location, f"{Path(dataroot)}: log.json field 'location'")  # it names the map file
        path = Path(dataroot) / MAP_EXPANSION_DIR / f"{location}.json"
        try:
            return cls(NuScenesMap(str(dataroot), location), config)
        except (OSError, ValueError, KeyError, TypeError, IndexError, AssertionError) as exc:
            # the devkit asserts on the map name and indexes the JSON without checks
            raise DataFormatError(f"{path}: not a readable nuScenes map expansion ({type(exc).__name__}: {exc})") from exc

    def match(self, xy: np.ndarray, yaw: float) -> Match | None:
        """The lane whose centre line is nearest `xy` among those running within the heading limit."""
        r = self.config.match_radius_m
        near = np.nonzero(np.all(self._lo - r <= xy, axis=1) & np.all(self._hi + r >= xy, axis=1))[0]
        best, best_d = None, r
        for i in near:
            poses = self.lanes[i].poses_N3
            d = np.linalg.norm(poses[:, :2] - xy, axis=1)
            ok = np.abs(_wrap(poses[:, 2] - yaw)) <= math.radians(self.config.match_heading_deg)
            if not ok.any():
                continue
            k = int(np.argmin(np.where(ok, d, np.inf)))
            if d[k] <= best_d:
                best, best_d = Match(int(i), k), float(d[k])
        return best

    def _path(self, a: int, b: int) -> list[int] | None:
        """Lanes from a to b (both included) following successors, or None within max_hops."""
        if a == b:
            return [a]
        queue, seen = deque([(a, [a])]), {a}
        while queue:
            node, path = queue.popleft()
            if len(path) > self.config.max_hops:
                continue
            for nxt in self.outgoing[node]:
                if nxt == b:
                    return [*path, b]
                if nxt not in seen:
                    seen.add(nxt)
                    queue.append((nxt, [*path, nxt]))
        return None

    def _side(self, a: int, xy_b: np.ndarray, yaw_b: float) -> float | None:
        """Signed offset (+ left) of a point on lane b from lane a's centre line, if b runs beside a."""
        poses = self.lanes[a].poses_N3
        d = np.linalg.norm(poses[:, :2] - xy_b, axis=1)
        k = int(np.argmin(d))
        if d[k] > self.config.max_neighbour_offset_m:
            return None
        if abs(float(_wrap(poses[k, 2] - yaw_b))) > math.radians(self.config.neighbour_heading_deg):
            return None
        x, y, yaw = poses[k]
        return float(-math.sin(yaw) * (xy_b[0] - x) + math.cos(yaw) * (xy_b[1] - y))

    def _passes_midpoint(self, lane: int, start_xy: np.ndarray, end_xy: np.ndarray) -> bool:
        """Does the way from start to end pass the lane's midpoint? (Points before a lane project onto
        its start, points after it onto its end.)"""
        poses, s = self.lanes[lane].poses_N3, self.lanes[lane].s_N
        half = s[-1] / 2

        def progress(p):
            return s[int(np.argmin(np.linalg.norm(poses[:, :2] - p, axis=1)))]

        return progress(start_xy) < half <= progress(end_xy)

    def direction(self, poses_T3: np.ndarray) -> tuple[DirectionAction | None, str]:
        """Direction over the poses (current first, then the future key frames; global x, y, yaw),
        or (None, why) when the map cannot say."""
        poses_T3 = np.asarray(poses_T3, dtype=np.float64)
        matches = [self.match(p[:2], float(p[2])) for p in poses_T3]
        if any(m is None for m in matches):
            return None, SOURCE_NO_LANE
        visited: list[int] = [matches[0].lane]
        lane_change = None
        for i in range(1, len(matches)):
            a, b = matches[i - 1].lane, matches[i].lane
            path = self._path(a, b)
            if path is not None:
                visited += path[1:]
                continue
            # the branches of a fork (a connector beside its sibling) or of a merge: no lane change
            if any(self._path(p, b) is not None for p in self.incoming[a]) or set(self.outgoing[a]) & set(self.outgoing[b]):
                visited.append(b)
                continue
            # a lane change, perhaps onto a lane beside one of a's successors
            candidates = [a, *self.outgoing[a]]
            sides = [s for s in (self._side(c, poses_T3[i, :2], float(poses_T3[i, 2])) for c in candidates) if s is not None]
            if not sides:
                return None, SOURCE_GRAPH_GAP
            side = min(sides, key=abs)
            if lane_change is None:
                lane_change = DirectionAction.CHANGE_LANE_LEFT if side > 0 else DirectionAction.CHANGE_LANE_RIGHT
            visited.append(b)
        back = self.config.turn_judged_before_end_steps if len(poses_T3) > 1 else 0.0
        end_xy = poses_T3[-1, :2] - back * (poses_T3[-1, :2] - poses_T3[-2, :2])
        for lane in dict.fromkeys(visited):
            if self.lanes[lane].turn is not None and self._passes_midpoint(lane, poses_T3[0, :2], end_xy):
                return self.lanes[lane].turn, SOURCE_MAP
        return (lane_change or DirectionAction.GO_STRAIGHT), SOURCE_MAP


def map_meta_action(graph: LaneGraph | None, poses_T3: np.ndarray, trajectory_action: MetaAction) -> tuple[MetaAction, str]:
    """The frame's meta action with the map's direction where the map can say (velocity and stop
    from the trajectory rule), else the trajectory rule's; with the label's source."""
    if graph is None:
        return trajectory_action, SOURCE_NO_MAP
    direction, source = graph.direction(poses_T3)
    if direction is None:
        return trajectory_action, source
    if trajectory_action.direction == DirectionAction.STOP:
        return trajectory_action, source
    return MetaAction(trajectory_action.velocity, direction), source
