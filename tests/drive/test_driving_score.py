"""Bench2Drive's route scores and NeuroNCAP's, on hand-built cases: each sub-score moves exactly where
its definition says and nowhere else."""

import numpy as np
import pytest

from occvla.drive.driving_score import (
    Infraction,
    InfractionEvent,
    comfort_pct,
    driving_score,
    efficiency_pct,
    infraction_penalty,
    is_success,
    neuroncap_score,
    route_completion_pct,
)
from occvla.metrics.plan_tracking import TrackedStates


def _event(kind: Infraction, speed: float = 5.0) -> InfractionEvent:
    return InfractionEvent(kind, 1.0, "hand-built", speed)


def test_penalties_are_bench2drives_and_multiply_per_event():
    assert infraction_penalty([]) == 1.0
    expected = {Infraction.COLLISION_PEDESTRIAN: 0.5, Infraction.COLLISION_VEHICLE: 0.6,
                Infraction.COLLISION_STATIC: 0.65, Infraction.RED_LIGHT: 0.7, Infraction.STOP_SIGN: 0.8}
    for kind, factor in expected.items():
        assert infraction_penalty([_event(kind)]) == pytest.approx(factor)
    assert infraction_penalty([_event(Infraction.COLLISION_VEHICLE)] * 2) == pytest.approx(0.36)
    assert infraction_penalty([_event(Infraction.RED_LIGHT), _event(Infraction.STOP_SIGN)]) == pytest.approx(0.56)


def test_driving_score_is_completion_times_penalty_and_success_needs_both():
    assert route_completion_pct(50.0, 200.0) == 25.0
    assert route_completion_pct(250.0, 200.0) == 100.0  # capped
    assert route_completion_pct(-3.0, 200.0) == 0.0
    with pytest.raises(ValueError, match="length must be positive"):
        route_completion_pct(1.0, 0.0)
    assert driving_score(80.0, []) == 80.0
    assert driving_score(80.0, [_event(Infraction.RED_LIGHT)]) == pytest.approx(56.0)
    assert is_success(100.0, [])
    assert not is_success(99.0, [])
    assert not is_success(100.0, [_event(Infraction.STOP_SIGN)])


def test_neuroncap_is_five_without_collision_and_scales_with_impact_speed():
    assert neuroncap_score([], 10.0) == 5.0
    assert neuroncap_score([_event(Infraction.RED_LIGHT)], 10.0) == 5.0  # not a collision
    assert neuroncap_score([_event(Infraction.COLLISION_STATIC, speed=10.0)], 10.0) == 0.0
    assert neuroncap_score([_event(Infraction.COLLISION_VEHICLE, speed=2.5)], 10.0) == pytest.approx(3.0)
    assert neuroncap_score([_event(Infraction.COLLISION_VEHICLE, speed=12.0)], 10.0) == 0.0  # faster than v_ref


def test_efficiency_compares_with_moving_traffic_only():
    assert efficiency_pct([5.0, 10.0], [10.0, 10.0]) == pytest.approx(75.0)
    assert efficiency_pct([5.0, 10.0], [None, 10.0]) == pytest.approx(100.0)
    assert efficiency_pct([5.0], [0.2]) is None  # standing traffic tells nothing


def _straight(speed_T: np.ndarray) -> TrackedStates:
    t = np.arange(len(speed_T)) * 0.1
    x = np.concatenate([[0.0], np.cumsum(speed_T[:-1] * 0.1)])
    accel = np.gradient(speed_T, 0.1)
    return TrackedStates(t, np.stack([x, np.zeros_like(x)], axis=1), np.zeros_like(t), speed_T, accel, np.zeros_like(t))


def test_comfort_is_the_share_of_two_second_windows_in_bounds():
    steady = _straight(np.full(41, 8.0))  # two windows, both comfortable
    assert comfort_pct(steady) == 100.0
    speeds = np.full(41, 8.0)
    speeds[25:] = np.maximum(8.0 - 8.0 * 0.1 * np.arange(1, 17), 0.0)  # 8 m/s^2 braking in the second window
    assert comfort_pct(_straight(speeds)) == 50.0
    assert comfort_pct(_straight(np.full(10, 8.0))) is None  # shorter than one window
