"""A synthetic frame's scoring scene (`metrics.pdm_score.ScoringScene`) from the simulator's truth, in
the ego frame of that key frame: every agent within range with its logged future at 10 Hz, the
drivable area (the main road with its shoulders, the crossing road), and the route (the ego's own
logged path from that frame on, so progress is measured along where it drove, continued straight
past the log's end so that a plan faster than the logged ego is not cut short).

For NAVSIM v2's sub-scores it also carries every lane of the layout with its direction (the main
road's forward and backward lanes, the crossing road's two), the intersection (where DDC and LK do not
apply), the light's stop line with the light's state at every 10 Hz step (world version 2; version 1
has no lights, and its scenes carry none), and the posted limit (version 2's signs).
"""

from __future__ import annotations

import math

import numpy as np
from shapely import affinity, box, unary_union
from shapely.geometry.base import BaseGeometry

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.metrics.pdm_lanes import ScoredLane
from occvla.metrics.pdm_score import ScoredAgent, ScoringScene
from occvla.metrics.pdm_traffic_light import RedLightStopLine
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates
from occvla.sim.drivable_area import drivable_area
from occvla.sim.ego import TURN_ARC_LEAD_M
from occvla.sim.occupancy import global_to_ego_xy
from occvla.sim.scene_sim import SceneSim
from occvla.sim.world import LANE_WIDTH_M, STOP_LINE_DEPTH_M, Layout

AGENT_RANGE_M = 80.0  # agents farther than this from the ego cannot matter within 3 s
STATIC_CATEGORIES = ("movable_object.",)  # NAVSIM's non-agent objects (a collision with them scores 1/2)
ROUTE_EXTENSION_M = 80.0  # past the log's end the route goes straight on: more than 3 s at any limit
# The intersection, for DDC and LK, reaches past the box where the roads overlap: the world's turn arcs
# start up to TURN_ARC_LEAD_M before the stop line and end a few metres beyond the main road's edge
# (a real map's junction polygon likewise covers the turning paths, not only the overlap).
TURN_EXIT_MARGIN_M = 5.0
HISTORY_KEYFRAMES = 3  # 1.5 s of logged past for history comfort, as NAVSIM's 1.5 s of history


def _to_ego(pose: tuple[float, float, float], xy_T2: np.ndarray, yaw_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = global_to_ego_xy(pose, xy_T2[:, 0], xy_T2[:, 1])
    return np.stack([x, y], axis=1), yaw_T - pose[2]


def _upsample(values_T: np.ndarray) -> np.ndarray:
    """Key-frame values (2 Hz) at 10 Hz over the same span, linearly."""
    t_key = np.arange(len(values_T)) * KEYFRAME_DT_S
    t = np.arange(0.0, t_key[-1] + 1e-9, TRACK_DT_S)
    return np.stack([np.interp(t, t_key, values_T[:, c]) for c in range(values_T.shape[1])], axis=1)


def scoring_scene(sim: SceneSim, frame: int) -> ScoringScene:
    """The scene frame `frame` is scored in; it needs the 3 s future (frame <= num_frames - 1 - 6)."""
    if frame + FUTURE_STEPS >= sim.num_frames:
        raise ValueError(f"frame {frame} of a {sim.num_frames}-frame scene has no full 3 s future to score")
    pose = sim.ego_poses[frame]
    agents = []
    for a in sim.agents:
        hist = np.array(a.history[frame : frame + FUTURE_STEPS + 1])  # (x, y, yaw, v) per key frame
        if math.hypot(hist[0, 0] - pose[0], hist[0, 1] - pose[1]) > AGENT_RANGE_M:
            continue
        fine = _upsample(np.column_stack([hist[:, 0], hist[:, 1], np.unwrap(hist[:, 2]), hist[:, 3]]))
        xy, yaw = _to_ego(pose, fine[:, :2], fine[:, 2])
        w, length, _ = a.cls.size_wlh
        agents.append(ScoredAgent(xy, yaw, fine[:, 3], length, w, not a.cls.category.startswith(STATIC_CATEGORIES)))
    drivable = _to_ego_geometry(pose, drivable_area(sim.layout))
    route_global = np.array([(x, y) for x, y, _ in sim.ego_poses[frame:]])
    last_yaw = sim.ego_poses[-1][2]
    beyond = route_global[-1] + ROUTE_EXTENSION_M * np.array([math.cos(last_yaw), math.sin(last_yaw)])
    route, _ = _to_ego(pose, np.vstack([route_global, beyond]), np.zeros(len(route_global) + 1))
    lanes = tuple(ScoredLane(_to_ego(pose, np.array(lane["centerline_xy"], dtype=np.float64), np.zeros(2))[0],
                             LANE_WIDTH_M) for lane in sim.layout.lanes())
    inter = _intersection(sim.layout)
    limit = None if sim.controls is None else sim.controls.limit_at(pose[0])
    return ScoringScene(tuple(agents), drivable, route, lanes=lanes,
                        intersection=None if inter is None else _to_ego_geometry(pose, inter),
                        red_lights=_red_lights(sim, frame), speed_limit_mps=limit)


def _to_ego_geometry(pose: tuple[float, float, float], geometry: BaseGeometry) -> BaseGeometry:
    moved = affinity.translate(geometry, -pose[0], -pose[1])
    return affinity.rotate(moved, -pose[2], origin=(0, 0), use_radians=True)


def _intersection(lay: Layout) -> BaseGeometry | None:
    if lay.intersection_x is None:
        return None
    half = lay.cross_half_width
    along_main = box(lay.intersection_entry_x() - TURN_ARC_LEAD_M, lay.road_right_y, lay.intersection_x + half,
                     lay.road_left_y)
    along_cross = box(lay.intersection_x - half, lay.road_right_y - TURN_EXIT_MARGIN_M, lay.intersection_x + half,
                      lay.road_left_y + TURN_EXIT_MARGIN_M)
    return unary_union([along_main, along_cross])


def _red_lights(sim: SceneSim, frame: int) -> tuple[RedLightStopLine, ...]:
    """The light's stop line across the forward lanes, with whether it holds traffic at each 10 Hz step:
    the state recorded at each key frame, held until the next (the world's drivers decide on key-frame
    states too). World version 1 has no light."""
    if sim.controls is None or sim.controls.light is None or sim.light_states is None:
        return ()
    lay = sim.layout
    entry = lay.intersection_entry_x()
    line = box(entry - STOP_LINE_DEPTH_M, -lay.n_forward * LANE_WIDTH_M, entry, 0.0)
    per_step = round(KEYFRAME_DT_S / TRACK_DT_S)
    steps = FUTURE_STEPS * per_step + 1
    holds = np.array([sim.light_states[frame + k // per_step].must_stop for k in range(steps)])
    return (RedLightStopLine(_to_ego_geometry(sim.ego_poses[frame], line), holds),)


def logged_history(sim: SceneSim, frame: int) -> TrackedStates | None:
    """The logged ego's last 1.5 s (fewer at a scene's start) at 10 Hz, ending at this frame's pose, in
    its ego frame (history comfort's past); None at the first frame."""
    if frame == 0:
        return None
    first = max(0, frame - HISTORY_KEYFRAMES)
    poses = np.array(sim.ego_poses[first : frame + 1])
    speeds = np.array(sim.ego_speeds[first : frame + 1])
    fine = _upsample(np.column_stack([poses[:, 0], poses[:, 1], np.unwrap(poses[:, 2]), speeds]))
    xy, yaw = _to_ego(sim.ego_poses[frame], fine[:, :2], fine[:, 2])
    t = (np.arange(len(fine)) - (len(fine) - 1)) * TRACK_DT_S
    yaw_rate = np.gradient(yaw, TRACK_DT_S)
    return TrackedStates(t, xy, yaw, fine[:, 3], np.gradient(fine[:, 3], TRACK_DT_S), fine[:, 3] * yaw_rate)


def logged_plan(sim: SceneSim, frame: int) -> tuple[np.ndarray, float]:
    """The ego's logged 3 s future as a plan (6 waypoints in its ego frame) and its speed then."""
    pose = sim.ego_poses[frame]
    future = np.array([(x, y) for x, y, _ in sim.ego_poses[frame + 1 : frame + 1 + FUTURE_STEPS]])
    xy, _ = _to_ego(pose, future, np.zeros(len(future)))
    return xy, float(sim.ego_speeds[frame])
