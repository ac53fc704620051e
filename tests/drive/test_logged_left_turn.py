"""The logged ego's left turns across oncoming traffic: the world's ego yields until it can clear its
arc, so the scorer never finds it at fault. Before the fix the ego accepted any oncoming gap over a
fixed 5 s, while driving its 12-13 m arc at the 5 m/s turn speed takes longer: in these scenes it
turned into an oncoming bus or motorcycle, and the PDM scorer rightly gave the logged ego NC = 0
(world 1, seed 3, scene 7, frames 15-17 of a 24-frame scene)."""

import math

import pytest
from shapely.geometry import Polygon

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M
from occvla.drive.logged_scene import logged_plan, scoring_scene
from occvla.metrics.pdm_score import drivable_area_compliance, no_at_fault_collision
from occvla.metrics.plan_tracking import track_plan
from occvla.sim.scenario import simulate_scene

# (world version, seed, scene, frames): every scene found where the ego hit oncoming traffic in a
# left turn (world 1: seeds 0-29 x 10 scenes at 40 frames and 0-5 at 24; world 2: seeds 0-19 x 10 at 40)
LEFT_TURNS_INTO_ONCOMING = [(1, 3, 7, 24), (2, 18, 1, 40), (2, 19, 4, 40)]


def _box(x, y, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy)
                    for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2),
                                   (-length / 2, width / 2))])


@pytest.mark.parametrize(("world_version", "seed", "scene", "frames"), LEFT_TURNS_INTO_ONCOMING)
def test_the_world_ego_waits_for_oncoming_traffic_before_a_left_turn(world_version, seed, scene, frames):
    sim = simulate_scene(seed, scene, frames, world_version)
    assert sim.layout.intersection_x is not None
    for f, (ex, ey, eyaw) in enumerate(sim.ego_poses):
        ego = _box(ex, ey, eyaw, EGO_LENGTH_M, EGO_WIDTH_M)
        for agent in sim.agents:
            x, y, yaw, _ = agent.history[f]
            w, length, _ = agent.cls.size_wlh
            assert not ego.intersects(_box(x, y, yaw, length, w)), (f, agent.cls.category)


def test_the_logged_ego_is_never_at_fault_in_the_world_1_left_turn_case():
    sim = simulate_scene(3, 7, 24, 1)
    for frame in range(24 - 6):  # every frame with a full 3 s future, 15-17 among them
        plan, speed = logged_plan(sim, frame)
        states, context = track_plan(plan, speed), scoring_scene(sim, frame)
        assert (no_at_fault_collision(states, context), drivable_area_compliance(states, context)) == (1.0, 1.0), frame
