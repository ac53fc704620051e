"""The plan the closed-loop expert hands the tracker: where the world's ego stands, the car stands
(slower than the stop test's 0.1 m/s), even though the ego's standing position is a few centimetres off
the car; where it moves, the car follows its positions (the lag is closed)."""

import math

import numpy as np
import pytest

from occvla.drive.closed_loop import STOP_SPEED_MPS, never_reversing, run_route
from occvla.drive.drive_policies import ExpertPolicy, expert_waypoints
from occvla.drive.driving_score import RouteEnd
from occvla.drive.routes import route_of_scene
from occvla.metrics.plan_tracking import track_plan

CAR = (100.0, 0.0, 0.0)  # global pose of the tracked car


def test_a_standing_expert_beside_the_car_is_a_stand_still_plan():
    # the expert stands 8 cm to the car's left for 1 s, then drives off at 1 m/s
    stand = np.array([100.0, 0.08])
    future = np.array([stand, stand, stand + (0.5, 0.0), stand + (1.0, 0.0), stand + (1.5, 0.0), stand + (2.0, 0.0)])
    waypoints = expert_waypoints(CAR, tuple(stand), future)
    assert waypoints[:2] == pytest.approx(np.zeros((2, 2)))
    assert waypoints[2:] == pytest.approx(future[2:] - CAR[:2])  # moving again: its positions, lag closed
    states = track_plan(never_reversing(waypoints), 0.25)
    assert states.speed_T[3:6].max() < STOP_SPEED_MPS  # stands within 0.3 s of the plan
    # the raw positions as targets: an 8 cm path in 0.5 s is driven as a creep still above the stop
    # speed at 0.3 s. (The linear reference of the first tracker crept at 0.16 m/s through the whole
    # 0.5 s; the smooth one slows to rest at 0.5 s, so only its first 0.3 s creep.)
    creep = track_plan(never_reversing(future - CAR[:2]), 0.25)
    assert creep.speed_T[:4].min() > STOP_SPEED_MPS


def test_a_moving_expert_is_followed_at_its_positions_in_the_car_frame():
    car = (10.0, 5.0, math.pi / 2)  # heading +y
    future = np.array([(9.9, 5.0 + d) for d in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)])
    waypoints = expert_waypoints(car, (9.9, 5.0), future)
    assert waypoints[:, 0] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert waypoints[:, 1] == pytest.approx([0.1] * 6)


def test_the_expert_stops_at_the_stop_sign_of_route_w101_s0011():
    # the route where the car crept at 0.1-0.4 m/s past the line while the expert stood
    route = route_of_scene(101, 11, 30)
    assert route.scenario == "stop sign"
    result = run_route(route, lambda start: ExpertPolicy(start.expert))
    assert result.end == RouteEnd.COMPLETED, result.end_detail
    assert result.events == []
    assert result.driven.speed_T.min() < STOP_SPEED_MPS
