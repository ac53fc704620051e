"""World version 2: the ego's speed changes have causes the cameras show, and it obeys them — it
never runs a red light, stands at a stop sign, keeps to the posted limit and slows before a lower
one, and changes lane only around a blocker or a truck / bus."""

from collections import Counter

import pytest

from occvla.constants import EGO_LENGTH_M, FUTURE_STEPS
from occvla.core.meta_action import DirectionAction, VelocityAction
from occvla.sim.agents import BUS, TRUCK, Motion
from occvla.sim.causal_ego import STOP_POINT_GAP_M
from occvla.sim.scenario import simulate_scene
from occvla.sim.scenario_causal import causal_features
from occvla.sim.traffic_control import LightState, TrafficLight

SEED, SCENES, FRAMES = 11, 40, 40


@pytest.fixture(scope="module")
def sims():
    return [simulate_scene(SEED, s, FRAMES, world_version=2) for s in range(SCENES)]


def _front(sim, f):
    return sim.ego_poses[f][0] + EGO_LENGTH_M / 2


def test_the_light_cycles_through_its_four_states_in_order():
    light = TrafficLight(x=100.0, green_s=10.0, red_s=8.0, offset_s=0.0)
    states = [light.state(t) for t in (0.0, 9.9, 10.0, 12.9, 13.0, 20.9, 21.0, 22.9, 23.0)]
    assert states == [LightState.GREEN, LightState.GREEN, LightState.AMBER, LightState.AMBER, LightState.RED,
                      LightState.RED, LightState.RED_AMBER, LightState.RED_AMBER, LightState.GREEN]


def test_the_ego_never_enters_the_intersection_on_red(sims):
    checked = 0
    for sim in sims:
        if sim.controls.light is None or sim.layout.intersection_x is None:
            continue
        line = sim.layout.intersection_entry_x()  # the painted stop line
        for f in range(sim.num_frames - 1):
            if sim.light_states[f].must_stop and _front(sim, f) < line - 0.01:
                checked += 1
                assert _front(sim, f + 1) <= line + 0.05, (sim.scene_index, f)
    assert checked > 20  # red phases with the ego before the line do occur


def test_the_ego_stands_at_a_stop_sign_before_crossing_its_line(sims):
    crossings = 0
    for sim in sims:
        if sim.controls.stop_sign is None:
            continue
        line = sim.layout.intersection_entry_x() - STOP_POINT_GAP_M
        cross = [f for f in range(1, sim.num_frames) if _front(sim, f - 1) < line <= _front(sim, f)]
        for f in cross:
            if _front(sim, 0) > line - 30.0:
                continue  # stood (or not) before the first written frame
            crossings += 1
            stood = [k for k in range(f) if sim.ego_speeds[k] < 0.1 and line - _front(sim, k) < 3.5]
            assert len(stood) >= 2, (sim.scene_index, f)  # >= 1 s at 2 Hz
    assert crossings >= 1


def test_the_ego_keeps_to_the_posted_limit(sims):
    for sim in sims:
        for f in range(sim.num_frames):
            x = sim.ego_poses[f][0]
            assert sim.ego_speeds[f] <= sim.controls.limit_at(x) + 0.3, (sim.scene_index, f)


def test_the_ego_reaches_a_lower_limit_by_its_sign(sims):
    checked = 0
    for sim in sims:
        signs = sim.controls.speed_signs
        for prev, sign in zip(signs[:-1], signs[1:], strict=True):
            if sign.limit_mps >= prev.limit_mps:
                continue
            passed = [f for f in range(1, sim.num_frames)
                      if sim.ego_poses[f - 1][0] < sign.x <= sim.ego_poses[f][0]]
            for f in passed:
                checked += 1
                assert sim.ego_speeds[f] <= sign.limit_mps + 0.6, (sim.scene_index, f)
    assert checked >= 1


def _lane_change_starts(sim):
    """Frames f where the ego leaves a lane centre at f - 1 and is on the next lane's centre within
    3 s, heading never more than 20 deg off the road (a turn arc is not a lane change)."""
    poses = sim.ego_poses
    for f in range(1, sim.num_frames - 6):
        y0 = poses[f - 1][1]
        if abs(poses[f][1] - y0) < 1e-6:
            continue
        window = poses[f : f + 6]
        if all(abs(yaw) < 0.35 for _, _, yaw in window) and any(abs(abs(y - y0) - 3.5) < 0.05 for _, y, _ in window):
            yield f


def test_lane_changes_pass_only_a_blocker_or_a_slow_class(sims):
    changes = 0
    for sim in sims:
        for f in _lane_change_starts(sim):
            changes += 1
            ex, ey, _ = sim.ego_poses[f - 1]
            ahead = [a for a in sim.agents
                     if abs(a.history[f - 1][1] - ey) < 1.6 and 0 < a.history[f - 1][0] - ex < 90.0
                     and a.motion in (Motion.PARKED, Motion.LANE)]
            nearest = min(ahead, key=lambda a: a.history[f - 1][0])
            assert nearest.motion == Motion.PARKED or nearest.cls in (TRUCK, BUS), (sim.scene_index, f)
    assert changes >= 3


def test_every_velocity_action_and_non_straight_directions_are_common(sims):
    vel = Counter(m.velocity for sim in sims for m in sim.intents)
    dirs = Counter(m.direction for sim in sims for m in sim.intents)
    n = sum(vel.values())
    for action in VelocityAction:
        assert vel[action] / n >= 0.10, vel  # the benchmark over 400 scenes reports the exact shares
    assert 1 - dirs[DirectionAction.GO_STRAIGHT] / n >= 0.10, dirs
    assert dirs[DirectionAction.STOP] and (dirs[DirectionAction.TURN_LEFT] or dirs[DirectionAction.TURN_RIGHT])


def test_the_visible_state_holds_no_speed_and_no_timer(sims):
    keys = set(sims[0].features[0])
    assert not {k for k in keys if "speed" in k or "timer" in k or "hold" in k}
    assert {"lead_gap", "light", "limit_kmh", "to_stop_line", "crosswalk_blocked"} <= keys
    assert len(sims[0].features) == FRAMES and len(sims[0].intents) == FRAMES
    assert causal_features.__doc__ and FUTURE_STEPS == 6
