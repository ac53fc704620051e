"""The rule-based expert (PDM-Closed style): it drives the route when it is free, stops behind a
standing car and at a held stop line, and scores high on the synthetic world's logged frames."""

import numpy as np
import pytest
from shapely import box as rect

from occvla.constants import EGO_LENGTH_M
from occvla.drive.expert import expert_plan
from occvla.drive.logged_scene import logged_plan, scoring_scene
from occvla.metrics.pdm_lanes import ScoredLane
from occvla.metrics.pdm_score import ScoredAgent, ScoringScene
from occvla.metrics.pdm_traffic_light import RedLightStopLine, traffic_light_compliance
from occvla.metrics.plan_comfort import MIN_LON_ACCEL, comfort_signals
from occvla.sim.scenario import simulate_scene

ROAD = rect(-20.0, -5.0, 200.0, 5.0)
ROUTE = np.array([[0.0, 0.0], [200.0, 0.0]])
LIMIT_MPS = 12.0


def _standing_car(x, n=31, length=4.6):
    return ScoredAgent(np.tile([x, 0.0], (n, 1)), np.zeros(n), np.zeros(n), length, 1.9, True)


def test_on_a_free_road_the_expert_drives_at_the_limit():
    expert = expert_plan(ScoringScene((), ROAD, ROUTE, speed_limit_mps=LIMIT_MPS), LIMIT_MPS)
    assert expert.best.scores.pdms == pytest.approx(1.0, abs=0.01)
    assert expert.best.lateral_offset_m == 0.0 and expert.best.target_speed_mps == pytest.approx(LIMIT_MPS)
    assert expert.best.progress_m == pytest.approx(3.0 * LIMIT_MPS, rel=0.05)
    assert len(expert.proposals) == 15 and expert.normaliser_progress_m == expert.best.progress_m


def test_the_expert_stops_behind_a_standing_car_without_touching_it():
    car_x = 22.0  # 10 m/s with 17 m to the car's rear: a firm but comfortable stop
    expert = expert_plan(ScoringScene((_standing_car(car_x),), ROAD, ROUTE, speed_limit_mps=LIMIT_MPS), 10.0)
    best = expert.best
    assert best.scores.nc == 1.0 and best.scores.ttc == 1.0
    front = best.states.xy_T2[:, 0].max() + EGO_LENGTH_M / 2
    assert front < car_x - 4.6 / 2  # short of the car's rear
    assert best.states.speed_T[-1] < 2.0  # (almost) standing at the horizon
    assert best.progress_m < expert_plan(ScoringScene((), ROAD, ROUTE, speed_limit_mps=LIMIT_MPS), 10.0).best.progress_m


def test_the_expert_stops_behind_a_standing_car_comfortably():
    # 10 m/s, 17.7 m to the car's rear: about 3.2 m/s^2 stops it with the 2 m standstill gap, inside
    # nuPlan's 4.05 m/s^2 bound
    expert = expert_plan(ScoringScene((_standing_car(22.0),), ROAD, ROUTE, speed_limit_mps=LIMIT_MPS), 10.0)
    assert expert.best.scores.c == 1.0
    assert comfort_signals(expert.best.states).lon_accel.min() > MIN_LON_ACCEL


def test_the_expert_brakes_harder_only_when_a_comfortable_stop_cannot_keep_clear():
    # 10 m/s, 13.7 m to the car's rear: a stop with the standstill gap needs about 4.4 m/s^2, so the
    # comfortable cap would run into the car; the expert brakes past the comfort bound instead
    car_x = 18.0
    best = expert_plan(ScoringScene((_standing_car(car_x),), ROAD, ROUTE, speed_limit_mps=LIMIT_MPS), 10.0).best
    assert best.scores.nc == 1.0
    assert best.states.xy_T2[:, 0].max() + EGO_LENGTH_M / 2 < car_x - 4.6 / 2
    assert comfort_signals(best.states).lon_accel.min() < MIN_LON_ACCEL


def test_the_expert_stops_at_a_held_stop_line_and_drives_through_a_free_one():
    line = rect(40.0, -3.0, 40.6, 3.0)
    held = ScoringScene((), ROAD, ROUTE, red_lights=(RedLightStopLine(line, np.ones(31, dtype=bool)),),
                        speed_limit_mps=LIMIT_MPS)
    free = ScoringScene((), ROAD, ROUTE, red_lights=(RedLightStopLine(line, np.zeros(31, dtype=bool)),),
                        speed_limit_mps=LIMIT_MPS)
    stopping, going = expert_plan(held, 12.0).best, expert_plan(free, 12.0).best
    assert traffic_light_compliance(stopping.states, held.red_lights) == 1.0
    assert stopping.states.xy_T2[-1, 0] + EGO_LENGTH_M / 2 < 40.0
    assert going.states.xy_T2[-1, 0] > 35.0  # the same start speed, nothing holding it


def test_a_route_without_length_is_refused():
    with pytest.raises(ValueError, match="route has no length"):
        expert_plan(ScoringScene((), ROAD, np.zeros((3, 2))), 0.0)


@pytest.mark.parametrize("world_version", [1, 2])
def test_the_expert_scores_high_on_logged_synthetic_frames(world_version):
    pdms = []
    for scene in range(3):
        sim = simulate_scene(11, scene, 20, world_version)
        for frame in range(0, 14, 4):
            context = scoring_scene(sim, frame)
            best = expert_plan(context, logged_plan(sim, frame)[1]).best
            assert best.scores.nc * best.scores.dac == 1.0, (scene, frame)
            pdms.append(best.scores.pdms)
    assert len(pdms) == 12 and np.mean(pdms) >= 0.9


def test_through_a_turn_the_expert_keeps_its_lane_rather_than_cut_the_corner_for_progress():
    # a right turn of 10 m radius: 1 m inside it the route's stations pass faster, so that proposal has
    # the best PDMS, but it stays off the lane's centreline the whole horizon (LK 0); the expert ranks
    # LK as NAVSIM v2 does and keeps the centreline
    radius, theta = 10.0, np.linspace(0.0, np.pi / 2, 30)
    arc = np.column_stack([10.0 + radius * np.sin(theta), -radius * (1 - np.cos(theta))])
    route = np.vstack([[[-20.0, 0.0], [10.0, 0.0]], arc[1:], [[10.0 + radius, -radius - 60.0]]])
    scene = ScoringScene((), rect(-30.0, -100.0, 100.0, 30.0), route, lanes=(ScoredLane(route, 3.5),),
                         speed_limit_mps=10.0)
    expert = expert_plan(scene, 5.0)
    inside = max((p for p in expert.proposals if p.lateral_offset_m == -1.0), key=lambda p: p.scores.pdms)
    assert inside.scores.pdms > expert.best.scores.pdms and inside.lane_keeping == 0.0
    assert expert.best.lateral_offset_m == 0.0 and expert.best.lane_keeping == 1.0
    assert expert.best.scores.pdms > 0.9
