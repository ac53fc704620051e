"""Stationary-obstacle routes exist and are drawn on request (`occvla drive --scenario`), so NeuroNCAP
is measured: the world's ego mostly steers around a blocker, and a route with a blocker in its lane is
named for it; a route whose logged drive ends standing completes only when the ego stands at its goal
(driving through it at speed is no completion: constant velocity runs into what the expert stopped for)."""

import json

import pytest

from occvla.cli import main as occvla_main
from occvla.drive.closed_loop import run_route
from occvla.drive.drive_policies import ConstantVelocityPolicy, ExpertPolicy
from occvla.drive.driving_score import RouteEnd
from occvla.drive.routes import STATIONARY_OBSTACLE, blocker_in_the_way, draw_routes, route_of_scene
from occvla.sim.scenario_causal import simulate_causal_scene

SEED = 101
BLOCKED_SCENE = 2  # seed 101 scene 2: a stopped truck in the ego's lane; the logged ego stands behind the queue


def test_a_blocker_in_the_egos_lane_names_the_route_and_one_beside_it_does_not():
    sim = simulate_causal_scene(SEED, BLOCKED_SCENE, 40)
    assert blocker_in_the_way(sim, 30)
    assert route_of_scene(SEED, BLOCKED_SCENE, 30).scenario == STATIONARY_OBSTACLE
    # the same scene with its ego a lane over (its blocker is then beside it, not ahead in its lane)
    sim.ego_poses = [(x, y - 3.5 if y > -3.5 else y + 3.5, yaw) for x, y, yaw in sim.ego_poses]
    assert not blocker_in_the_way(sim, 30)


def test_draw_routes_finds_the_scenario_asked_for_and_refuses_unknown_names():
    routes = draw_routes(SEED, 2, 30, scenario=STATIONARY_OBSTACLE)
    assert [r.route_id for r in routes] == ["w101-s0002", "w101-s0005"]
    assert all(r.scenario == STATIONARY_OBSTACLE for r in routes)
    with pytest.raises(ValueError, match="not one of"):
        draw_routes(SEED, 1, 30, scenario="parking")
    with pytest.raises(ValueError, match="give a route of 1 steps of scenario 'stationary obstacle'"):
        draw_routes(SEED, 1, 1, scenario=STATIONARY_OBSTACLE)  # a 0.5 s drive is never a route: gives up


def test_a_standing_goal_is_completed_by_standing_and_neuroncap_scores_it():
    route = route_of_scene(SEED, BLOCKED_SCENE, 30)
    assert route.ends_standing
    expert = run_route(route, lambda start: ExpertPolicy(start.expert))
    assert expert.end == RouteEnd.COMPLETED and expert.events == [], expert.end_detail
    assert expert.scores()["neuroncap"] == 5.0
    cv = run_route(route, lambda start: ConstantVelocityPolicy())
    assert cv.end == RouteEnd.COLLISION, cv.end_detail  # it passed the goal at speed and ran into the queue
    assert cv.scores()["neuroncap"] < 5.0


def test_occvla_drive_scenario_flag(tmp_path, capsys):
    out = tmp_path / "so"
    args = ["drive", "--world-seed", str(SEED), "--routes", "1", "--route-frames", "30", "--scenario",
            STATIONARY_OBSTACLE, "--policy", "expert", "--out", str(out)]
    assert occvla_main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["routes"] == ["w101-s0002"] and summary["summary"]["neuroncap"] == 5.0
    assert "1 stationary obstacle routes" in summary["header"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        occvla_main([*args[:-4], "--scenario", "parking", "--policy", "cv", "--out", str(tmp_path / "x")])
    assert "invalid choice: 'parking'" in capsys.readouterr().err
