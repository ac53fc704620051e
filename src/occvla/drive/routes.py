"""Closed-loop routes drawn from a causal world (version 2): one route per scene of a world seed the
models never trained on.

A route starts where the scene's written frame 0 is (after its burn-in: a drive already under way)
and follows the path the world's own ego drove in that scene (`simulate_causal_scene`, the logged
drive), for `frames` steps of 0.5 s: its goal is the end of that path. The scenario is named from what
the logged ego reacted to on the way (its per-frame `StopCause`), the most demanding first: a route
with a static blocker is a "stationary obstacle" route whatever else it holds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from occvla.constants import KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction
from occvla.sim.scenario_causal import simulate_causal_scene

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
SCENE_FRAMES = 40  # the scene each route is drawn from: 20 s after its burn-in, as `occvla synth` writes
MIN_ROUTE_LENGTH_M = 15.0  # a logged drive shorter than this (stood at a light throughout) is no route
TIME_LIMIT_FACTOR = 1.5  # a route times out at this many times the logged drive's duration ...
TIME_LIMIT_SLACK_S = 10.0  # ... plus this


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
    time_limit_s: float
    path_xy: tuple[tuple[float, float], ...]  # the logged path, global, one point per step

    def to_json(self) -> dict:
        d = asdict(self)
        d.pop("path_xy")
        return d


def path_length_m(path_xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path_xy, axis=0), axis=1).sum())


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
    scenario = next((name for kind, name in SCENARIO_BY_CAUSE if kind in causes), FREE_DRIVING)
    turns = [i.direction for i in sim.intents[:frames] if i.direction in (DirectionAction.TURN_LEFT,
                                                                          DirectionAction.TURN_RIGHT)]
    turn = turns[0].text if turns else "none"
    limit = frames * KEYFRAME_DT_S * TIME_LIMIT_FACTOR + TIME_LIMIT_SLACK_S
    return Route(f"w{world_seed}-s{scene_index:04d}", world_seed, scene_index, frames, scenario, turn,
                 round(length, 3), round(float(sim.ego_speeds[0]), 3), limit, tuple(map(tuple, path.tolist())))


def draw_routes(world_seed: int, count: int, frames: int, first_scene: int = 0) -> list[Route]:
    """`count` routes of the world seed, from its scenes in order (skipping too-short drives)."""
    if count < 1:
        raise ValueError(f"--routes must be at least 1, got {count}")
    routes: list[Route] = []
    scene = first_scene
    while len(routes) < count:
        if scene - first_scene > 20 * count:  # never loops forever on a degenerate setting
            raise ValueError(f"world seed {world_seed}: only {len(routes)} of {scene - first_scene} scenes "
                             f"give a route of {frames} steps")
        route = route_of_scene(world_seed, scene, frames)
        if route is not None:
            routes.append(route)
        scene += 1
    return routes
