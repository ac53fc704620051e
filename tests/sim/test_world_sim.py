"""The simulated world itself: the ego never drives into anyone, motion is continuous, and the
scene is a pure function of (seed, scene index)."""

import math

import pytest
from shapely.geometry import Polygon

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction
from occvla.sim.scenario import simulate_scene

SCENES, FRAMES = 24, 40


def _box(x, y, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy)
                    for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2),
                                   (-length / 2, width / 2))])


@pytest.mark.parametrize("world_version", [1, 2])
def test_ego_never_overlaps_another_agent_and_never_jumps(world_version):
    directions = set()
    for scene in range(SCENES):
        sim = simulate_scene(5, scene, FRAMES, world_version)
        directions |= {m.direction for m in sim.intents}
        for f, (ex, ey, eyaw) in enumerate(sim.ego_poses):
            ego = _box(ex, ey, eyaw, EGO_LENGTH_M, EGO_WIDTH_M)
            for agent in sim.agents:
                x, y, yaw, _ = agent.history[f]
                if abs(x - ex) < 20 and abs(y - ey) < 20:
                    w, length, _ = agent.cls.size_wlh
                    assert not ego.intersects(_box(x, y, yaw, length, w)), (scene, f, agent.cls.category)
        for (x0, y0, _), (x1, y1, _), v0, v1 in zip(sim.ego_poses[:-1], sim.ego_poses[1:], sim.ego_speeds[:-1],
                                                     sim.ego_speeds[1:], strict=True):
            assert math.hypot(x1 - x0, y1 - y0) <= (v0 + v1) / 2 * KEYFRAME_DT_S + 1e-6
    # the rules produce every kind of manoeuvre somewhere
    assert {DirectionAction.STOP, DirectionAction.TURN_LEFT, DirectionAction.TURN_RIGHT} <= directions
    assert directions & {DirectionAction.CHANGE_LANE_LEFT, DirectionAction.CHANGE_LANE_RIGHT}


@pytest.mark.parametrize("world_version", [1, 2])
def test_scene_is_a_pure_function_of_seed_and_index(world_version):
    a, b = simulate_scene(3, 4, 12, world_version), simulate_scene(3, 4, 12, world_version)
    assert a.ego_poses == b.ego_poses and a.intents == b.intents
    assert [ag.history for ag in a.agents] == [ag.history for ag in b.agents]
    assert simulate_scene(3, 5, 12, world_version).ego_poses != a.ego_poses
