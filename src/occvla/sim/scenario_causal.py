"""One scene of the causal world (world version 2): the layout and traffic of version 1, plus the
regulation the ego obeys and the cameras show (speed-limit signs, a traffic light or a stop sign at
the intersection), the causal ego (`causal_ego.CausalEgo`), traffic that keeps to the posted limit by
class and stops at the light, and a burn-in, so that written frames start at a random point of a
drive already under way (no opening transient nobody can see).

Per frame it records, beside version 1's truth, the light's state (the renderer draws it) and the
ego's cause (what it reacted to; the chain of thought can name it), and a visible-state feature
vector (`causal_features`) for the ceiling benchmark.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from occvla.constants import EGO_LENGTH_M, FUTURE_STEPS, KEYFRAME_DT_S
from occvla.sim.agents import BUS, CAR, MOTORCYCLE, TRUCK, Agent, AgentArrays, AgentClass, Motion, step_agent
from occvla.sim.causal_ego import REACT_RANGE_M, SLOW_CLASSES, STOP_POINT_GAP_M, CausalEgo
from occvla.sim.ego import LC_DURATION_S
from occvla.sim.intent import intent_at
from occvla.sim.scene_sim import (
    FEATURE_CAP_M,
    INTERSECTION_MIN_X_M,
    INTERSECTION_PROB,
    EgoTrack,
    SceneSim,
    scene_rng,
)
from occvla.sim.traffic import TrafficStyle, spawn_agents
from occvla.sim.traffic_control import (
    GREEN_S_RANGE,
    RED_S_RANGE,
    SPEED_LIMITS_KMH,
    Controls,
    LightState,
    SpeedSign,
    StopSign,
    TrafficLight,
    furniture,
    light_holds,
)
from occvla.sim.world import Layout, Turn, make_layout

BURN_IN_STEPS_RANGE = (4, 40)  # 2-20 s of driving before the first written frame
LIGHT_PROB = 0.5  # of the intersections; the others have a stop sign
SIGN_REPEAT_M = 60.0  # limit signs repeat (zone repeaters), so one is in view front or back
LIMIT_CHANGE_PROB = 0.7  # a scene's road changes its posted limit once
AGENT_STOP_STAND_S = 1.0


def _vehicle_limit_factor(rng: np.random.Generator, cls: AgentClass) -> float:
    if cls.category in SLOW_CLASSES:
        return float(rng.uniform(0.5, 0.75))
    return float(rng.uniform(0.9, 1.05))


def _slow_lead_class(rng: np.random.Generator) -> AgentClass:
    return TRUCK if rng.random() < 0.6 else BUS


CAUSAL_TRAFFIC = TrafficStyle(_vehicle_limit_factor, _slow_lead_class, crossing_trigger_m=(30.0, 60.0),
                              crossing_prob=0.8, traffic_spacing_m=60.0)


def _controls(rng: np.random.Generator, layout: Layout, length: float) -> Controls:
    first = int(rng.choice(SPEED_LIMITS_KMH))
    change_x = float(rng.uniform(0.2, 0.8) * length) if rng.random() < LIMIT_CHANGE_PROB else None
    second = int(rng.choice([k for k in SPEED_LIMITS_KMH if k != first]))
    signs = []
    x = layout.x_min + float(rng.uniform(0, SIGN_REPEAT_M))
    while x < layout.x_max:
        limit = second if change_x is not None and x >= change_x else first
        signs.append(SpeedSign(x, limit))
        x += SIGN_REPEAT_M
    if change_x is not None:  # the change itself is posted at its own point
        signs = [s for s in signs if abs(s.x - change_x) > 15.0] + [SpeedSign(change_x, second)]
    if layout.intersection_x is not None:  # no sign on the intersection box or its stop line
        lo, hi = layout.intersection_entry_x() - 12.0, layout.intersection_x + layout.cross_half_width + 8.0
        signs = [s for s in signs if not lo <= s.x <= hi]
    signs.sort(key=lambda s: s.x)
    light = stop = None
    if layout.intersection_x is not None:
        if rng.random() < LIGHT_PROB:
            green, red = float(rng.uniform(*GREEN_S_RANGE)), float(rng.uniform(*RED_S_RANGE))
            light = TrafficLight(layout.intersection_entry_x(), green, red, 0.0)
            light = dataclasses.replace(light, offset_s=float(rng.uniform(0, light.cycle_s)))
        else:
            stop = StopSign(layout.intersection_entry_x())
    return Controls(tuple(signs), light, stop)


@dataclasses.dataclass
class CausalStart:
    """A causal scene at t = 0, before any step: what `simulate_causal_scene` runs, and what the
    closed loop (occvla.drive) drives in. `burn_in` is the number of steps before the first written frame."""

    layout: Layout
    controls: Controls
    ego: CausalEgo
    agents: list[Agent]
    burn_in: int
    steps: int  # steps simulate_causal_scene runs for `frames` written frames


def start_causal_scene(seed: int, scene_index: int, frames: int) -> CausalStart:
    rng = scene_rng(seed, scene_index)
    burn_in = int(rng.integers(BURN_IN_STEPS_RANGE[0], BURN_IN_STEPS_RANGE[1] + 1))
    v_max = max(SPEED_LIMITS_KMH) / 3.6
    steps = burn_in + frames - 1 + FUTURE_STEPS
    length = (v_max + 1) * (steps + 1) * KEYFRAME_DT_S + 80.0
    with_inter = bool(rng.random() < INTERSECTION_PROB)
    # reached around a third of the way through the written frames
    v_typ = 0.7 * float(np.mean(SPEED_LIMITS_KMH)) / 3.6
    inter_x = max(INTERSECTION_MIN_X_M, v_typ * KEYFRAME_DT_S * (burn_in + frames * float(rng.uniform(0.2, 0.6))))
    layout = make_layout(rng, length, with_inter, inter_x)
    controls = _controls(rng, layout, length)
    statics, _faces = furniture(controls, layout.road_right_y)
    layout = dataclasses.replace(layout, structures=layout.structures + statics)
    lane = int(rng.integers(layout.n_forward))
    route = layout.lane_turns[lane] if layout.intersection_x is not None else Turn.NONE
    ego = CausalEgo(layout, lane, controls.limit_at(0.0), controls.limit_at(0.0), route, controls=controls)
    # the blocker stands where the written frames will see it
    reach = v_typ * KEYFRAME_DT_S * burn_in
    style = dataclasses.replace(CAUSAL_TRAFFIC, blocker_x_range=(reach + 30.0, reach + 30.0 + v_typ * KEYFRAME_DT_S * frames))
    agents = spawn_agents(rng, layout, ego, length, style)
    return CausalStart(layout, controls, ego, agents, burn_in, steps)


def simulate_causal_scene(seed: int, scene_index: int, frames: int) -> SceneSim:
    start = start_causal_scene(seed, scene_index, frames)
    layout, controls, ego, agents, burn_in, steps = (start.layout, start.controls, start.ego, start.agents,
                                                     start.burn_in, start.steps)
    stood: dict[int, float] = {}
    for a in agents:
        a.record()
    features, speeds, lights, causes = [], [], [], []

    def observe() -> None:
        features.append(causal_features(ego, agents))
        speeds.append(ego.v)
        lights.append(None if controls.light is None else controls.light.state(ego.t_s))
        causes.append(ego.cause)

    observe()
    for _ in range(steps):
        extra = [ego.as_obstacle()]
        to_cw = layout.crosswalk_x - ego.x if ego.phase == "main" else -1.0
        regulate_agents(agents, controls, layout, ego.t_s, stood)
        ego.step(agents)
        if layout.intersection_x is not None and ego.phase == "main":
            ego.route = layout.lane_turns[ego.lane]  # the route is the arrow of the lane it drives in
        arrays = AgentArrays(agents)
        for a in agents:
            step_agent(a, agents, extra, KEYFRAME_DT_S, to_cw, arrays)
            a.record()
        observe()
    intents = [intent_at(ego.log, burn_in + t) for t in range(frames)]
    keep = slice(burn_in, burn_in + frames)
    for a in agents:
        a.history[:] = a.history[keep]
    driven = burn_in + frames  # steps 0 .. the last written frame
    track = EgoTrack(tuple(ego.poses[:driven]), tuple(speeds[:driven]), tuple(s.accel for s in ego.log[:driven]),
                     burn_in)
    return SceneSim(scene_index, layout, ego.poses[keep], speeds[keep], agents, intents, features[keep], frames,
                    world_version=2, controls=controls, light_states=lights[keep], causes=causes[keep],
                    ego_track=track)


def regulate_agents(agents: list[Agent], controls: Controls, layout: Layout, t_s: float,
                     stood: dict[int, float]) -> None:
    """Traffic in the ego's direction keeps to the posted limit and stops at the light / stop sign."""
    entry = None if layout.intersection_x is None else layout.intersection_entry_x() - STOP_POINT_GAP_M
    for i, a in enumerate(agents):
        if a.motion != Motion.LANE or a.axis != 0:
            continue
        if a.limit_factor is not None:
            a.v_des = a.limit_factor * controls.limit_at(a.x)
        if a.direction < 0 or entry is None:
            continue
        ahead = entry - (a.x + a.length / 2)
        a.stop_at = None
        if controls.light is not None and light_holds(controls.light, t_s, a.v, ahead):
            a.stop_at = entry
        elif controls.stop_sign is not None and ahead > -0.5 and stood.get(i, 0.0) < AGENT_STOP_STAND_S:
            a.stop_at = entry
            if a.v < 0.1 and ahead < 3.0:
                stood[i] = stood.get(i, 0.0) + KEYFRAME_DT_S


# --- the visible one-frame state -----------------------------------------------------------------
LIGHT_CODES = {None: 0.0, LightState.GREEN: 1.0, LightState.AMBER: 2.0, LightState.RED: 3.0,
               LightState.RED_AMBER: 4.0}
DISTANCE_FEATURES = ("lead_gap", "to_stop_line", "to_crosswalk", "to_intersection", "next_sign_distance")


def causal_features(ego: CausalEgo, agents: list[Agent]) -> dict[str, float]:
    """What one frame's six images show of the ego's situation (no speeds, no timers): the lead, its
    class and its nuScenes attribute (moving or stopped: annotated per frame), the posted limit and the next sign, the light's colour, a stop sign, pedestrians on
    the zebra, the intersection and the lane's arrow, lane-change room."""
    lay, c = ego.layout, ego.controls
    main = ego.phase == "main"
    cap = FEATURE_CAP_M
    gap, lead_cls, static, moving = cap, 0.0, 0.0, 0.0
    if main:
        lead = ego.lead_agent(agents)
        if lead is not None and lead[1] < cap:
            agent, gap = lead[0], lead[1]
            static = float(agent.motion == Motion.PARKED)
            # nuScenes' per-frame attribute (vehicle.moving / stopped), which the CoT states too
            moving = float(agent.attribute() == "vehicle.moving")
            lead_cls = {CAR.category: 1.0, TRUCK.category: 2.0, BUS.category: 2.0,
                        MOTORCYCLE.category: 3.0}.get(agent.cls.category, 4.0)
    front = ego.x + EGO_LENGTH_M / 2
    to_line = cap
    to_inter = cap
    if lay.intersection_x is not None and main:
        to_line = float(np.clip(lay.intersection_entry_x() - front, -cap, cap))
        to_inter = float(np.clip(lay.intersection_entry_x() - ego.x, -cap, cap))
    light = c.light.state(ego.t_s) if c.light is not None and main and -5.0 < to_line < cap else None
    nxt = c.next_sign(ego.x)
    near_arrow = lay.intersection_x is not None and main and 0.0 <= to_inter <= REACT_RANGE_M
    arrow = lay.lane_turns[ego.lane] if near_arrow else Turn.NONE
    left_ok = ego.lane > 0 and main and ego.lane_free(ego.lane - 1, agents)
    right_ok = ego.lane + 1 < lay.n_forward and main and ego.lane_free(ego.lane + 1, agents)
    return {
        "lead_gap": float(min(gap, cap)),
        "lead_class": lead_cls,
        "lead_static": static,
        "lead_moving": moving,
        "limit_kmh": c.limit_at(ego.x) * 3.6,
        "next_sign_kmh": 0.0 if nxt is None or nxt.x - ego.x > cap else nxt.limit_kmh,
        "next_sign_distance": cap if nxt is None else float(min(nxt.x - ego.x, cap)),
        "light": LIGHT_CODES[light],
        "stop_sign": float(c.stop_sign is not None and main and -5.0 < to_line < cap),
        "to_stop_line": to_line,
        "crosswalk_blocked": float(main and ego.crosswalk_blocked(agents)),
        "to_crosswalk": float(np.clip(lay.crosswalk_x - ego.x, -cap, cap)) if main else cap,
        "to_intersection": to_inter,
        "arrow_left": float(arrow == Turn.LEFT),
        "arrow_straight": float(arrow == Turn.STRAIGHT),
        "arrow_right": float(arrow == Turn.RIGHT),
        "turning": float(ego.phase == "arc"),
        "lane_change_progress": 0.0 if ego.lc is None else float(min(ego.lc.elapsed_s / LC_DURATION_S, 1.0)),
        "lanes_left": float(ego.lane),
        "lanes_right": float(lay.n_forward - 1 - ego.lane),
        "left_lane_free": float(left_ok),
        "right_lane_free": float(right_ok),
    }
