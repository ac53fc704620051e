"""The NAVSIM-style scorer on hand-built scenes: the bicycle tracker follows a feasible plan and not an
impossible one, and every sub-score fails exactly where it should and nowhere else."""

import numpy as np
import pytest
from shapely import box as rect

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
from occvla.metrics.plan_comfort import is_comfortable
from occvla.metrics.plan_tracking import track_plan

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
    # brakes to a stop 2 m short of a standing car: no collision, but at 10 m/s 0.9 s ahead it would be there
    stop = np.array([[4.5, 0.0], [8.0, 0.0], [10.5, 0.0], [12.0, 0.0], [12.5, 0.0], [12.5, 0.0]])
    states = track_plan(stop, 10.0)
    scene = _scene(_agent(12.5 + 2.0 + 2.3 + 2.0))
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
