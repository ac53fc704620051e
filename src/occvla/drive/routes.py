"""Closed-loop routes drawn from a causal world (version 2): one route per scene of a world seed the
models never trained on.

A route starts where the scene's written frame 0 is (after its burn-in: a drive already under way)
and follows the path the world's own ego drove in that scene (`simulate_causal_scene`, the logged
drive), for `frames` steps of 0.5 s: its goal is the end of that path. The scenario is named from what
the logged ego reacted to on the way (its per-frame `StopCause`), the most demanding first: a route
with a static blocker in the ego's way is a "stationary obstacle" route whatever else it holds. The
world's ego mostly passes a blocker by changing lanes (it stops for one, cause "blocker", only when
the neighbouring lane is taken), so a blocker is in the way when it stands in the ego's lane ahead at
some step of the route, whether the ego then stopped or steered around it.

Where the logged drive ends standing (behind a blocker or a queue, at a red light or a stop sign), its
goal is a stop: the route is complete once the ego stands there, not when it drives through the goal
at speed (it would otherwise "complete" a red-light route before reaching the line it runs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from occvla.constants import KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction
from occvla.sim.agents import LANE_HALF_CORRIDOR_M, Motion
from occvla.sim.causal_ego import REACT_RANGE_M
from occvla.sim.scenario_causal import simulate_causal_scene
from occvla.sim.scene_sim import SceneSim

# What the logged ego reacted to -> the scenario's name, in order of precedence.
SCENARIO_BY_CAUSE = (
    ("blocker", "stationary obstacle"),
    ("red_light", "red light"),
    ("stop_sign", "stop sign"),
    ("pedestrian", "crossing pedestrian"),
    ("yield", "unprotected turn"),
    ("lead", "car following"),
)
FREE_DRIVING = "free driving"
STATIONARY_OBSTACLE = "stationary obstacle"
SCENARIOS = (*(name for _, name in SCENARIO_BY_CAUSE), FREE_DRIVING)
# draw_routes looks at most this many scenes per route asked for (a stationary-obstacle route is ~1 scene in 10)
MAX_SCENES_PER_ROUTE = 50
SCENE_FRAMES = 40  # the scene each route is drawn from: 20 s after its burn-in, as `occvla synth` writes
MIN_ROUTE_LENGTH_M = 15.0  # a logged drive shorter than this (stood at a light throughout) is no route
TIME_LIMIT_FACTOR = 1.5  # a route times out at this many times the logged drive's duration ...
TIME_LIMIT_SLACK_S = 10.0  # ... plus this
STANDING_END_MPS = 0.5  # the logged drive ending slower than this ends standing: its goal is a stop


@dataclass(frozen=True)
class Route:
    route_id: str
    world_seed: int
    scene_index: int
    frames: int  # steps of the logged drive the route covers
    scenario: str
    turn: str  # the logged ego's turn on the route ("none" when it drives straight)
    length_m: float  # along the logged path, start to goal
    start_speed_mps: float
    ends_standing: bool  # the logged drive stands at the goal: the route is complete when the ego stands there
    time_limit_s: float
    path_xy: tuple[tuple[float, float], ...]  # the logged path, global, one point per step

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("path_xy")
        return d


def path_length_m(path_xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path_xy, axis=0), axis=1).sum())


def blocker_in_the_way(sim: SceneSim, frames: int) -> bool:
    """Does a static blocker (a stopped car or truck, roadworks' barriers: `traffic.spawn_agents`) stand
    in the logged ego's lane within REACT_RANGE_M ahead of it at one of the route's steps, the ego on
    the main road heading along it? (Parked cars at the kerb and cones beside the lane are not.)"""
    blockers = [a for a in sim.agents if a.motion == Motion.PARKED and not a.parked
                and sim.layout.road_right_y <= a.y <= 0.0 and a.cls.category != "movable_object.trafficcone"]
    for x, y, yaw in sim.ego_poses[: frames + 1]:
        if np.cos(yaw) < 0.9:
            continue
        if any(0.0 < a.x - x < REACT_RANGE_M and abs(a.y - y) <= LANE_HALF_CORRIDOR_M for a in blockers):
            return True
    return False


def route_of_scene(world_seed: int, scene_index: int, frames: int) -> Route | None:
    """The route of one scene, or None when its logged drive is too short to be one."""
    if not 1 <= frames <= SCENE_FRAMES:
        raise ValueError(f"a route covers 1 to {SCENE_FRAMES} steps of its scene, got frames={frames}")
    sim = simulate_causal_scene(world_seed, scene_index, SCENE_FRAMES)
    path = np.array([(x, y) for x, y, _ in sim.ego_poses[: frames + 1]])
    length = path_length_m(path)
    if length < MIN_ROUTE_LENGTH_M:
        return None
    causes = {c.kind for c in (sim.causes or [])[: frames + 1] if c is not None}
    if blocker_in_the_way(sim, frames):
        causes.add("blocker")
    scenario = next((name for kind, name in SCENARIO_BY_CAUSE if kind in causes), FREE_DRIVING)
    turns = [i.direction for i in sim.intents[:frames] if i.direction in (DirectionAction.TURN_LEFT,
                                                                          DirectionAction.TURN_RIGHT)]
    turn = turns[0].text if turns else "none"
    limit = frames * KEYFRAME_DT_S * TIME_LIMIT_FACTOR + TIME_LIMIT_SLACK_S
    return Route(f"w{world_seed}-s{scene_index:04d}", world_seed, scene_index, frames, scenario, turn,
                 round(length, 3), round(float(sim.ego_speeds[0]), 3), bool(sim.ego_speeds[frames] < STANDING_END_MPS),
                 limit, tuple(map(tuple, path.tolist())))


def draw_routes(world_seed: int, count: int, frames: int, first_scene: int = 0,
                scenario: str | None = None) -> list[Route]:
    """`count` routes of the world seed, from its scenes in order (skipping too-short drives and, with
    `scenario`, the routes of other scenarios)."""
    if count < 1:
        raise ValueError(f"--routes must be at least 1, got {count}")
    if scenario is not None and scenario not in SCENARIOS:
        raise ValueError(f"--scenario {scenario!r}: not one of {', '.join(SCENARIOS)}")
    routes: list[Route] = []
    scene = first_scene
    while len(routes) < count:
        if scene - first_scene >= MAX_SCENES_PER_ROUTE * count:  # never loops forever on a degenerate setting
            what = f"{frames} steps" + ("" if scenario is None else f" of scenario {scenario!r}")
            raise ValueError(f"world seed {world_seed}: only {len(routes)} of {scene - first_scene} scenes "
                             f"from scene {first_scene} give a route of {what}")
        route = route_of_scene(world_seed, scene, frames)
        if route is not None and (scenario is None or route.scenario == scenario):
            routes.append(route)
        scene += 1
    return routes
