"""The closed loop on held-out routes of the causal world: the route starts where the world's written
frame 0 is; the expert (the world's own ego, its plans tracked by the bicycle model) drives its routes
without an infraction; constant velocity collides where the expert does not; a policy whose plan is
unusable fails its route with the reason recorded instead of crashing the run."""

import dataclasses

import numpy as np
import pytest

from occvla.drive.closed_loop import run_route
from occvla.drive.drive_policies import ConstantVelocityPolicy, ExpertPolicy, PolicyPlan
from occvla.drive.driving_score import RouteEnd
from occvla.drive.live_world import start_route_world
from occvla.drive.routes import SCENE_FRAMES, draw_routes, route_of_scene
from occvla.sim.scenario_causal import simulate_causal_scene

SEED = 101  # held out: the demo trains on world seed 0
# scenes of seed 101 where the logged ego follows a lead, stops at a stop sign, follows a truck
SCENES = (4, 5, 7)


def expert(start):
    return ExpertPolicy(start.expert)


def test_a_route_starts_at_the_written_frame_0_of_its_scene():
    for scene in (0, 3):
        sim = simulate_causal_scene(SEED, scene, SCENE_FRAMES)
        start = start_route_world(SEED, scene, SCENE_FRAMES)
        assert start.world.ego_poses[0] == pytest.approx(sim.ego_poses[0])
        assert [a.history[0] for a in start.world.agents] == [a.history[0] for a in sim.agents]


def test_routes_name_their_scenario_and_follow_the_logged_drive():
    routes = draw_routes(SEED, 3, 20)
    assert [r.route_id for r in routes] == ["w101-s0000", "w101-s0001", "w101-s0002"]
    assert {r.scenario for r in routes} <= {"car following", "crossing pedestrian", "free driving", "stop sign",
                                             "red light", "stationary obstacle", "unprotected turn"}
    assert all(r.length_m >= 15.0 and len(r.path_xy) == 21 for r in routes)
    with pytest.raises(ValueError, match="1 to 40 steps"):
        route_of_scene(SEED, 0, 41)


@pytest.fixture(scope="module")
def driven():
    routes = [route_of_scene(SEED, s, 30) for s in SCENES]
    return {(r.scene_index, name): run_route(r, make) for r in routes
            for name, make in (("expert", expert), ("cv", lambda start: ConstantVelocityPolicy()))}


def test_the_expert_completes_every_route_without_an_infraction(driven):
    for scene in SCENES:
        result = driven[(scene, "expert")]
        assert result.end == RouteEnd.COMPLETED, (scene, result.end_detail)
        assert result.events == [] and result.scores()["driving_score"] == 100.0


def test_constant_velocity_collides_where_the_expert_does_not(driven):
    cv = [driven[(s, "cv")] for s in SCENES]
    assert any(r.end == RouteEnd.COLLISION for r in cv)
    assert np.mean([r.scores()["driving_score"] for r in cv]) < 100.0 - 20.0


class _FixedPlan:
    needs_images = False

    def __init__(self, name, waypoints):
        self.name, self.waypoints = name, waypoints

    def plan(self, obs):
        if isinstance(self.waypoints, Exception):
            raise self.waypoints
        return PolicyPlan(np.asarray(self.waypoints, dtype=float))


@pytest.mark.parametrize("waypoints, reason", [
    (np.full((6, 2), np.nan), "non-finite"),
    (np.zeros((5, 2)), "shape (5, 2)"),
    (RuntimeError("model exploded"), "RuntimeError: model exploded"),
])
def test_an_unusable_plan_fails_the_route_with_its_reason(waypoints, reason):
    route = dataclasses.replace(route_of_scene(SEED, 0, 10), time_limit_s=2.0)
    result = run_route(route, lambda start: _FixedPlan("bad", waypoints))
    assert result.end == RouteEnd.POLICY_FAILURE and reason in result.end_detail
    assert result.scores()["driving_score"] == 0.0 and not result.scores()["success"]
