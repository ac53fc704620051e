"""One scene end to end in world coordinates: layout, agents, the ego, and the per-frame truth.

`simulate_scene(seed, scene_index, frames, world_version)` is a pure function of its arguments:
rendering and file writing read its result, so worker count can never change what a scene contains.
World version 1 (here) is the rule ego of sessions 1-7, kept so that worlds written by it can be
re-simulated (the visible-scene classifier reads a world's truth that way); version 2 is the
causal, visible world (`scenario_causal`).
"""

from __future__ import annotations

import numpy as np

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.sim.agents import Agent, AgentArrays, step_agent
from occvla.sim.ego import LC_DURATION_S, Ego
from occvla.sim.intent import intent_at
from occvla.sim.scenario_causal import simulate_causal_scene
from occvla.sim.scene_sim import (
    FEATURE_CAP_M,
    INTERSECTION_MIN_X_M,
    INTERSECTION_PROB,
    EgoTrack,
    SceneSim,
    frame_boxes,
    scene_rng,
)
from occvla.sim.synth_config import WORLD_VERSIONS
from occvla.sim.traffic import spawn_agents
from occvla.sim.world import Turn, make_layout

__all__ = ["WORLD_VERSIONS", "SceneSim", "frame_boxes", "scene_rng", "simulate_scene"]

V_DES_RANGE_MPS = (8.0, 13.0)
V0_RANGE_MPS = (5.0, 12.0)
EXPECTED_SPEED_FRACTION = 0.75
ARROW_VISIBLE_M = 50.0  # the nearer arrow is painted ~18 m before the stop line




def simulate_scene(seed: int, scene_index: int, frames: int, world_version: int = 1) -> SceneSim:
    if world_version == 2:
        return simulate_causal_scene(seed, scene_index, frames)
    if world_version != 1:
        raise ValueError(f"world_version must be one of {WORLD_VERSIONS}, got {world_version!r}")
    rng = scene_rng(seed, scene_index)
    duration = frames * KEYFRAME_DT_S
    v_des = float(rng.uniform(*V_DES_RANGE_MPS))
    length = (V_DES_RANGE_MPS[1] + 1) * (duration + FUTURE_STEPS * KEYFRAME_DT_S) + 80.0
    with_inter = bool(rng.random() < INTERSECTION_PROB)
    # reached around a third of the way through the scene (the ego averages below its desired speed)
    inter_x = max(INTERSECTION_MIN_X_M, EXPECTED_SPEED_FRACTION * v_des * duration * float(rng.uniform(0.3, 0.55)))
    layout = make_layout(rng, length, with_inter, inter_x)
    lane = int(rng.integers(layout.n_forward))
    route = Turn.NONE
    if layout.intersection_x is not None:
        route = layout.lane_turns[int(rng.integers(layout.n_forward))]
    ego = Ego(layout, lane, float(rng.uniform(*V0_RANGE_MPS)), v_des, route)
    agents = spawn_agents(rng, layout, ego, length)
    for a in agents:
        a.record()
    features = [_features(ego, agents)]
    speeds = [ego.v]
    # FUTURE_STEPS extra steps so every written frame has a complete 3 s truth window.
    for _ in range(frames - 1 + FUTURE_STEPS):
        extra = [ego.as_obstacle()]  # followers see the ego in its lane, also while it turns away
        to_cw = layout.crosswalk_x - ego.x if ego.phase == "main" else -1.0
        ego.step(agents)
        arrays = AgentArrays(agents)
        for a in agents:
            step_agent(a, agents, extra, KEYFRAME_DT_S, to_cw, arrays)
            a.record()
        features.append(_features(ego, agents))
        speeds.append(ego.v)
    intents = [intent_at(ego.log, t) for t in range(frames)]
    for a in agents:
        del a.history[frames:]
    # the drive starts at the first written frame (no burn-in in version 1)
    track = EgoTrack(tuple(ego.poses[:frames]), tuple(speeds[:frames]), tuple(s.accel for s in ego.log[:frames]), 0)
    return SceneSim(scene_index, layout, ego.poses[:frames], speeds[:frames], agents, intents, features[:frames], frames,
                    ego_track=track)


def _features(ego: Ego, agents: list[Agent]) -> dict[str, float]:
    lay = ego.layout
    gap, v_lead, static = ego.lead(ego.y, agents) if ego.phase == "main" else (None, 0.0, False)
    to_inter = FEATURE_CAP_M
    if lay.intersection_x is not None and ego.phase == "main":
        to_inter = min(FEATURE_CAP_M, max(-FEATURE_CAP_M, lay.intersection_entry_x() - ego.x))
    to_cw = lay.crosswalk_x - ego.x if ego.phase == "main" else FEATURE_CAP_M
    # painted arrows can only be read once the ego is near the intersection
    near = lay.intersection_x is not None and 0.0 <= to_inter <= ARROW_VISIBLE_M
    arrow = lay.lane_turns[ego.lane] if ego.phase == "main" and near else Turn.NONE
    left_ok = ego.lane > 0 and ego.phase == "main" and ego.lane_free(ego.lane - 1, agents)
    right_ok = ego.lane + 1 < lay.n_forward and ego.phase == "main" and ego.lane_free(ego.lane + 1, agents)
    stop = ego.stop_distance(agents)
    return {
        "ego_speed": ego.v,
        "lead_gap": FEATURE_CAP_M if gap is None else min(gap, FEATURE_CAP_M),
        "lead_speed": ego.v if gap is None else v_lead,
        "lead_static": float(static),
        "left_lane_free": float(left_ok),
        "right_lane_free": float(right_ok),
        "lanes_left": float(ego.lane),
        "lanes_right": float(lay.n_forward - 1 - ego.lane),
        "crosswalk_blocked": float(ego.crosswalk_blocked(agents)),
        "to_crosswalk": float(np.clip(to_cw, -FEATURE_CAP_M, FEATURE_CAP_M)),
        "to_intersection": float(to_inter),
        "arrow_left": float(arrow == Turn.LEFT),
        "arrow_straight": float(arrow == Turn.STRAIGHT),
        "arrow_right": float(arrow == Turn.RIGHT),
        "turning": float(ego.phase == "arc"),
        "lane_change_progress": 0.0 if ego.lc is None else float(min(ego.lc.elapsed_s / LC_DURATION_S, 1.0)),
        "stop_distance": FEATURE_CAP_M if stop is None else float(np.clip(stop, -FEATURE_CAP_M, FEATURE_CAP_M)),
    }


