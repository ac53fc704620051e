"""The tracker's smooth reference: a plan of smooth motion is tracked as smooth motion (no burst of
acceleration after every 0.5 s waypoint), so that two consecutive plans of one steady drive pass
NAVSIM's extended comfort, and a plan that stops is never asked to reverse."""

import math

import numpy as np
import pytest

from occvla.metrics.plan_extended_comfort import two_frame_extended_comfort
from occvla.metrics.plan_reference import plan_reference
from occvla.metrics.plan_tracking import TRACK_DT_S, track_plan

KEY_S = 0.5


def _plan_from(distance, curvature_per_m, t0):
    """The 6 waypoints of a car whose distance along a circle (or line) is distance(t), planned at t0
    in the car's frame then; and its speed then."""
    def pose(t):
        s = distance(t)
        if curvature_per_m == 0.0:
            return np.array([s, 0.0]), 0.0
        return np.array([math.sin(curvature_per_m * s), 1 - math.cos(curvature_per_m * s)]) / curvature_per_m, \
            curvature_per_m * s

    origin, heading = pose(t0)
    to_car = np.array([[math.cos(heading), math.sin(heading)], [-math.sin(heading), math.cos(heading)]])
    plan = np.array([to_car @ (pose(t0 + KEY_S * (i + 1))[0] - origin) for i in range(6)])
    speed = (distance(t0 + 1e-5) - distance(t0 - 1e-5)) / 2e-5
    return plan, speed


def test_a_constant_acceleration_plan_is_tracked_at_that_acceleration_without_steps():
    for accel in (1.0, -1.5):
        plan, speed = _plan_from(lambda t, a=accel: 10.0 * t + a * t * t / 2, 0.0, 0.0)
        states = track_plan(plan, speed)
        # the linear reference drove 0.2 .. 2.2 m/s^2 for a 1 m/s^2 plan, stepping up at every waypoint
        assert states.accel_lon_T == pytest.approx(np.full(31, accel), abs=0.05)
        assert np.abs(np.diff(states.accel_lon_T)).max() < 0.05
        assert states.xy_T2[-1, 0] == pytest.approx(plan[-1, 0], abs=0.05)


def test_the_reference_speed_and_acceleration_are_continuous_across_waypoints():
    plan, speed = _plan_from(lambda t: 8.0 * t - 2.0 * math.cos(t), 0.0, 0.3)  # speed 8 + 2 sin(t)
    reference = plan_reference(plan, speed)
    assert not reference.monotone and reference.speed_T[0] == pytest.approx(speed)
    # at 10 Hz a continuous speed changes by about accel x 0.1 s per step: at most 2 x 0.1 here
    assert np.abs(np.diff(reference.speed_T)).max() < 2.0 * TRACK_DT_S * 1.2
    assert np.abs(np.diff(reference.accel_T)).max() < 2.0 * TRACK_DT_S * 1.5  # |jerk| <= 2 m/s^3


@pytest.mark.parametrize(
    "distance, curvature",
    [(lambda t: 10.0 * t, 0.0), (lambda t: 8.0 * t, 1 / 25), (lambda t: 5.0 * t + 0.5 * t * t, 0.0),
     (lambda t: 12.0 * t - 0.75 * t * t, 0.0), (lambda t: 4.0 * t + 0.4 * t * t, 1 / 20),
     (lambda t: 8.0 * t - 2.0 * math.cos(t), 0.0)],
    ids=["cruise", "steady-turn", "accelerate", "brake", "accelerate-in-turn", "varying-speed"],
)
def test_consecutive_plans_of_one_smooth_drive_pass_extended_comfort(distance, curvature):
    # each plan from where the drive is then: what a policy that plans the same drive every 0.5 s gives
    # (with the linear reference all but the cruise failed: EC 0.0 at every start time tried)
    for t0 in (0.0, 1.0, 2.0):
        before, speed_before = _plan_from(distance, curvature, t0)
        now, speed_now = _plan_from(distance, curvature, t0 + KEY_S)
        assert two_frame_extended_comfort(track_plan(now, speed_now), track_plan(before, speed_before)) == 1.0, t0


def test_extended_comfort_still_fails_a_plan_that_changes_its_mind():
    cruise, speed = _plan_from(lambda t: 10.0 * t, 0.0, 0.0)
    brake, _ = _plan_from(lambda t: 10.0 * t - 1.5 * t * t, 0.0, 0.0)  # 0.5 s later: braking at 3 m/s^2
    assert two_frame_extended_comfort(track_plan(brake, speed), track_plan(cruise, speed)) == 0.0


def test_a_plan_that_stops_is_never_asked_to_reverse():
    stop = np.array([[4.5, 0.0], [8.0, 0.0], [10.5, 0.0], [12.0, 0.0], [12.5, 0.0], [12.5, 0.0]])
    reference = plan_reference(stop, 10.0)
    assert reference.monotone  # the spline through these would overshoot 12.5 m and come back
    assert np.all(np.diff(reference.along_T) >= 0.0) and reference.along_T.max() <= 12.5
    states = track_plan(stop, 10.0)
    assert states.xy_T2[-1, 0] == pytest.approx(12.5, abs=0.1) and states.speed_T[-1] == 0.0


def test_past_the_plan_s_end_the_pursuit_follows_the_plan_s_end_curvature():
    plan, speed = _plan_from(lambda t: 8.0 * t, 1 / 25, 0.0)
    reference = plan_reference(plan, speed)
    assert reference.end_curvature_per_m == pytest.approx(1 / 25, rel=0.01)
    yaw_rate = np.gradient(track_plan(plan, speed).yaw_T, TRACK_DT_S)
    # a steady turn stays one: 8 m/s on 25 m is 0.32 rad/s to the horizon (the straight continuation
    # unwound it to 0.11 rad/s over the last second; the continuation's target, placed by the straight
    # distance left to the end rather than along the path, still lets it ease to 0.26)
    assert yaw_rate[5:] == pytest.approx(np.full(26, 8.0 / 25), abs=0.07)


def test_bad_plans_and_speeds_are_refused_by_name():
    with pytest.raises(ValueError, match="plan"):
        plan_reference(np.zeros((6, 3)), 1.0)
    with pytest.raises(ValueError, match="plan"):
        plan_reference(np.full((6, 2), np.nan), 1.0)
    with pytest.raises(ValueError, match="speed_mps"):
        plan_reference(np.zeros((6, 2)), -1.0)
