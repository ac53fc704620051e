"""The NAVSIM-style scorer on hand-built scenes: the bicycle tracker follows a feasible plan and not an
impossible one, and every sub-score (v1's and v2's) fails exactly where it should and nowhere else."""

import dataclasses

import numpy as np
import pytest
from shapely import box as rect

from occvla.metrics.epdms import EPDMSubScores, human_filtered, score_plan_extended
from occvla.metrics.pdm_lanes import ScoredLane, driving_direction_compliance, lane_keeping
from occvla.metrics.pdm_score import (
    PDMSubScores,
    ScoredAgent,
    ScoringScene,
    drivable_area_compliance,
    ego_progress,
    no_at_fault_collision,
    route_progress_m,
    score_plan,
    time_to_collision,
)
from occvla.metrics.pdm_traffic_light import RedLightStopLine, traffic_light_compliance
from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_extended_comfort import history_comfort, two_frame_extended_comfort
from occvla.metrics.plan_tracking import TrackedStates, track_plan

ROAD = rect(-20.0, -5.0, 150.0, 5.0)  # a straight road 10 m wide along +x
ROUTE = np.array([[-20.0, 0.0], [150.0, 0.0]])


def _straight(speed, steps=6):
    return np.array([[speed * 0.5 * (k + 1), 0.0] for k in range(steps)])


def _agent(x, y=0.0, speed=0.0, dynamic=True, length=4.6, width=1.9, n=31):
    xs = x + speed * 0.1 * np.arange(n)
    return ScoredAgent(np.stack([xs, np.full(n, y)], axis=1), np.zeros(n), np.full(n, speed), length, width, dynamic)


def _scene(*agents):
    return ScoringScene(tuple(agents), ROAD, ROUTE)


def test_the_tracker_follows_a_feasible_plan_and_cannot_teleport():
    states = track_plan(_straight(10.0), 10.0)
    assert len(states.t_s) == 31 and states.t_s[-1] == pytest.approx(3.0)
    assert states.xy_T2[-1, 0] == pytest.approx(30.0, abs=0.5) and abs(states.xy_T2[:, 1]).max() < 0.05
    jump = np.array([[5.0, 0.0], [10.0, 0.0], [15.0, 40.0], [20.0, 40.0], [25.0, 40.0], [30.0, 40.0]])
    tracked = track_plan(jump, 10.0)
    assert tracked.xy_T2[10, 1] < 15.0  # 1 s after the jump was planned, the car is far from its 40 m
    assert np.all(np.abs(np.diff(tracked.xy_T2, axis=0)).max() <= 10.0 * 0.1 * 1.6)


def test_a_clean_plan_scores_one_everywhere():
    states = track_plan(_straight(10.0), 10.0)
    scores = score_plan(states, _scene(_agent(60.0, speed=10.0), _agent(20.0, y=3.5, speed=10.0)), 30.0)
    assert scores == PDMSubScores(nc=1.0, dac=1.0, ttc=1.0, ep=pytest.approx(1.0, abs=0.02), c=1.0)
    assert scores.pdms == pytest.approx(1.0, abs=0.01)


def test_collisions_are_scored_by_fault_and_by_what_was_hit():
    states = track_plan(_straight(10.0), 10.0)
    assert no_at_fault_collision(states, _scene(_agent(15.0))) == 0.0  # into a standing car
    assert no_at_fault_collision(states, _scene(_agent(15.0, dynamic=False, length=0.6, width=2.2))) == 0.5  # a barrier
    rear = _agent(-12.0, speed=16.0)  # a faster car closing from behind hits the ego's rear
    assert no_at_fault_collision(states, _scene(rear)) == 1.0
    standing = track_plan(np.zeros((6, 2)), 0.0)
    assert no_at_fault_collision(standing, _scene(_agent(12.0, speed=-8.0))) == 1.0  # the ego stands
    assert no_at_fault_collision(states, _scene(_agent(1.0, y=0.5))) == 1.0  # overlapping at t = 0
    assert no_at_fault_collision(states, _scene(_agent(15.0, y=3.5))) == 1.0  # the next lane


def test_leaving_the_drivable_area_fails_dac_only_there():
    veer = np.array([[5.0, 0.5], [10.0, 2.0], [15.0, 4.5], [20.0, 7.0], [25.0, 9.0], [30.0, 10.0]])
    assert drivable_area_compliance(track_plan(veer, 10.0), _scene()) == 0.0
    assert drivable_area_compliance(track_plan(_straight(10.0), 10.0), _scene()) == 1.0


def test_ttc_fails_when_a_constant_velocity_projection_meets_an_agent_ahead_without_a_collision():
    # brakes to a stop 1 m short of a standing car: no collision, but its constant-velocity projection
    # 0.9 s ahead at about 3 m/s reaches the car. (1 m, not the 2 m of the first version: the linear
    # reference's tracker overran the plan's stop by 0.9 m; the smooth one stops within 0.1 m of it.)
    stop = np.array([[4.5, 0.0], [8.0, 0.0], [10.5, 0.0], [12.0, 0.0], [12.5, 0.0], [12.5, 0.0]])
    states = track_plan(stop, 10.0)
    assert states.xy_T2[-1, 0] == pytest.approx(12.5, abs=0.1)
    scene = _scene(_agent(12.5 + 2.0 + 2.3 + 1.0))
    assert no_at_fault_collision(states, scene) == 1.0 and time_to_collision(states, scene) == 0.0
    assert time_to_collision(states, _scene(_agent(18.8, y=3.5))) == 1.0  # beside, not ahead
    assert time_to_collision(track_plan(_straight(10.0), 10.0), _scene(_agent(60.0, speed=10.0))) == 1.0


def test_progress_is_relative_to_the_best_of_agent_and_expert_and_one_below_five_metres():
    assert route_progress_m(np.array([[0.0, 1.0], [20.0, -1.0]]), ROUTE) == pytest.approx(20.0)
    assert ego_progress(10.0, 20.0) == 0.5 and ego_progress(25.0, 20.0) == 1.0
    assert ego_progress(2.0, 4.0) == 1.0 and ego_progress(-3.0, 20.0) == 0.0


def test_comfort_fails_on_a_hard_stop_and_pdms_weighs_the_sub_scores():
    assert is_comfortable(track_plan(_straight(10.0), 10.0)) == 1.0
    slam = np.array([[3.0, 0.0], [3.5, 0.0], [3.5, 0.0], [3.5, 0.0], [3.5, 0.0], [3.5, 0.0]])
    assert is_comfortable(track_plan(slam, 14.0)) == 0.0
    assert PDMSubScores(1.0, 1.0, 1.0, 0.5, 1.0).pdms == pytest.approx((5 + 2.5 + 2) / 12)
    assert PDMSubScores(0.5, 1.0, 1.0, 1.0, 1.0).pdms == pytest.approx(0.5)
    assert PDMSubScores(1.0, 0.0, 1.0, 1.0, 1.0).pdms == 0.0


# --- NAVSIM v2's sub-scores -----------------------------------------------------------------------
STOP_SHORT = np.array([[4.5, 0.0], [8.0, 0.0], [10.5, 0.0], [12.0, 0.0], [12.5, 0.0], [12.5, 0.0]])  # 10 m/s to rest


def _lane(y, forward=True):
    ends = [[-50.0, y], [200.0, y]]
    return ScoredLane(np.array(ends if forward else ends[::-1]), 3.5)


def _route_at(y):
    return np.array([[-50.0, y], [200.0, y]])


def test_ddc_counts_the_metres_driven_against_the_lane_direction_within_one_second():
    # the ego starts in the oncoming lane (y = 0, pointing -x); its route's lane is 3.5 m to the right
    lanes, route = (_lane(-3.5), _lane(0.0, forward=False)), _route_at(-3.5)
    assert driving_direction_compliance(track_plan(_straight(1.0), 1.0), lanes, route) == 1.0  # 1.1 m in 1 s
    assert driving_direction_compliance(track_plan(_straight(3.0), 3.0), lanes, route) == 0.5  # 3.3 m
    assert driving_direction_compliance(track_plan(_straight(10.0), 10.0), lanes, route) == 0.0  # 11 m
    fast = track_plan(_straight(10.0), 10.0)
    assert driving_direction_compliance(fast, lanes, route, intersection=rect(-5.0, -10.0, 40.0, 10.0)) == 1.0
    assert driving_direction_compliance(fast, (_lane(-3.5),), route) == 1.0  # in no lane: not oncoming
    crossing = ScoredLane(np.array([[0.0, -50.0], [0.0, 50.0]]), 3.5)  # perpendicular: neither way
    assert driving_direction_compliance(fast, (_lane(-3.5), crossing), route) == 1.0
    assert driving_direction_compliance(fast, (), route) == 1.0  # no lane map: nothing to check


def test_lane_keeping_fails_only_after_two_seconds_beyond_half_a_metre_outside_intersections():
    states, route = track_plan(_straight(10.0), 10.0), _route_at(0.0)
    assert lane_keeping(states, (_lane(0.0),), route) == 1.0
    assert lane_keeping(states, (_lane(-0.4),), route) == 1.0  # 0.4 m off: within the limit
    assert lane_keeping(states, (_lane(-0.8),), route) == 0.0  # 0.8 m off for 3 s
    # 0.8 m off, but 1.6 s of it inside an intersection: 1.5 s left to count, under 2 s
    assert lane_keeping(states, (_lane(-0.8),), route, intersection=rect(10.0, -5.0, 25.0, 5.0)) == 1.0
    # the lane under the ego points the other way: the nearest lane of the route's direction is 3.5 m off
    assert lane_keeping(states, (_lane(0.0, forward=False), _lane(-3.5)), route) == 0.0
    # a plan that is off by 0.8 m for only the first 1.5 s, then in the lane
    late = track_plan(_straight(10.0), 10.0)
    lane_from_15m = ScoredLane(np.array([[15.0, 0.0], [200.0, 0.0]]), 3.5)
    assert lane_keeping(late, (ScoredLane(np.array([[-50.0, -0.8], [15.0, -0.8]]), 3.5), lane_from_15m), route) == 1.0


def test_tlc_fails_on_driving_onto_a_held_stop_line_and_nowhere_else():
    line = rect(19.4, -2.0, 20.0, 2.0)
    through = track_plan(_straight(10.0), 10.0)  # passes x = 20 m at about 1.8 s
    red, green = np.ones(31, dtype=bool), np.zeros(31, dtype=bool)
    assert traffic_light_compliance(through, (RedLightStopLine(line, red),)) == 0.0
    assert traffic_light_compliance(through, (RedLightStopLine(line, green),)) == 1.0
    turns_red_after = np.arange(31) >= 25  # red only once the ego is past the line
    assert traffic_light_compliance(through, (RedLightStopLine(line, turns_red_after),)) == 1.0
    stops = track_plan(STOP_SHORT, 10.0)  # stands with its front about 15.7 m out
    assert traffic_light_compliance(stops, (RedLightStopLine(rect(16.0, -2.0, 16.6, 2.0), red),)) == 1.0
    on_the_line_at_start = rect(1.0, -2.0, 1.6, 2.0)  # entered before this horizon: clearing, not running
    assert traffic_light_compliance(through, (RedLightStopLine(on_the_line_at_start, red),)) == 1.0
    assert traffic_light_compliance(through, ()) == 1.0  # no light state (real nuScenes)


def _history(speed, yaw_rate=0.0, steps=16):
    t = np.arange(steps) * 0.1 - (steps - 1) * 0.1
    return TrackedStates(t, np.stack([speed * t, np.zeros(steps)], axis=1), yaw_rate * t, np.full(steps, speed),
                         np.zeros(steps), np.full(steps, speed * yaw_rate))


def test_history_comfort_fails_a_comfortable_plan_that_breaks_with_how_the_car_was_moving():
    straight = track_plan(_straight(10.0), 10.0)
    assert history_comfort(straight, None) == 1.0 == history_comfort(straight, _history(10.0))
    assert history_comfort(straight, _history(10.0, yaw_rate=0.05)) == 1.0
    # turning at 0.6 rad/s (inside the bound), then straight at once: the yaw acceleration is not
    assert history_comfort(straight, _history(10.0, yaw_rate=0.6)) == 0.0


def test_extended_comfort_compares_consecutive_plans_and_is_undefined_without_one():
    cruise = track_plan(_straight(10.0), 10.0)
    assert two_frame_extended_comfort(cruise, track_plan(_straight(10.0), 10.0)) == 1.0
    assert two_frame_extended_comfort(track_plan(STOP_SHORT, 10.0), cruise) == 0.0  # cruising, then braking
    assert two_frame_extended_comfort(cruise, None) is None


def test_epdms_weights_and_leaves_out_an_undefined_ec():
    perfect = EPDMSubScores(nc=1.0, dac=1.0, ddc=1.0, tlc=1.0, ep=1.0, ttc=1.0, lk=1.0, hc=1.0, ec=1.0)
    assert perfect.epdms == 1.0
    half_ep = EPDMSubScores(1.0, 1.0, 1.0, 1.0, ep=0.5, ttc=1.0, lk=1.0, hc=1.0, ec=None)
    assert half_ep.epdms == pytest.approx((2.5 + 5 + 2 + 2) / 14)
    assert EPDMSubScores(1.0, 1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0, ec=1.0).epdms == pytest.approx((2.5 + 5 + 2 + 2 + 2) / 16)
    assert EPDMSubScores(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, lk=0.0, hc=1.0, ec=0.0).epdms == pytest.approx(12 / 16)
    assert EPDMSubScores(1.0, 1.0, ddc=0.5, tlc=1.0, ep=1.0, ttc=1.0, lk=1.0, hc=1.0, ec=1.0).epdms == 0.5
    assert EPDMSubScores(1.0, 1.0, 1.0, tlc=0.0, ep=1.0, ttc=1.0, lk=1.0, hc=1.0, ec=1.0).epdms == 0.0


def test_the_human_filter_forgives_exactly_what_the_human_also_failed():
    agent = EPDMSubScores(nc=0.0, dac=1.0, ddc=0.0, tlc=1.0, ep=0.4, ttc=0.0, lk=0.0, hc=1.0, ec=0.0)
    human = EPDMSubScores(nc=1.0, dac=1.0, ddc=0.0, tlc=1.0, ep=1.0, ttc=1.0, lk=0.0, hc=1.0, ec=0.0)
    filtered = human_filtered(agent, human)
    assert (filtered.ddc, filtered.lk) == (1.0, 1.0)
    assert (filtered.nc, filtered.ttc, filtered.ep, filtered.ec) == (0.0, 0.0, 0.4, 0.0)  # EC is never filtered
    assert human_filtered(agent, dataclasses.replace(human, ddc=0.5)).ddc == 0.0  # 1/2 is not a failure


def test_the_extended_scorer_reads_the_scene_s_lanes_and_lights():
    states = track_plan(_straight(10.0), 10.0)
    plain = score_plan_extended(states, _scene(), 30.0)
    assert (plain.ddc, plain.tlc, plain.lk, plain.ec) == (1.0, 1.0, 1.0, None) and plain.epdms == pytest.approx(1.0, abs=0.02)
    light = RedLightStopLine(rect(19.4, -5.0, 20.0, 5.0), np.ones(31, dtype=bool))
    scene = ScoringScene((), ROAD, ROUTE, lanes=(_lane(0.0, forward=False), _lane(-3.5)), red_lights=(light,))
    scored = score_plan_extended(states, scene, 30.0, previous=track_plan(_straight(10.0), 10.0))
    assert (scored.ddc, scored.tlc, scored.lk, scored.ec, scored.nc, scored.dac) == (0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
    assert scored.epdms == 0.0 and score_plan(states, scene, 30.0).pdms == pytest.approx(1.0, abs=0.01)
