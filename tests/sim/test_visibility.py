"""Per-object visibility as nuScenes defines it: occlusion by other things only, not by the object's
own near face. Frames are built through the real path (a simulated layout, voxelise, SensorModel)
with hand-placed agents in the ego lane."""

import math

import numpy as np
import pytest

from occvla.sim import nuscenes_tables as nt
from occvla.sim.agents import CAR, TRUCK, AgentClass
from occvla.sim.occupancy import Box, ego_to_global_xy, object_voxels, voxelise
from occvla.sim.scenario import frame_boxes, simulate_scene
from occvla.sim.sensors import SensorModel
from occvla.sim.world import GROUND_TOP_Z

IMAGE_SIZE = 32  # the visibility uses the mask rig's fixed-resolution depth buffer at any image size


@pytest.fixture(scope="module")
def sensors() -> SensorModel:
    return SensorModel(IMAGE_SIZE)


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(0, 0, 1)


def _agent(pose, ahead_m: float, cls: AgentClass, instance: int) -> Box:
    """An agent `ahead_m` straight ahead of the ego, heading the ego's way (seen end-on from behind)."""
    (x,), (y,) = ego_to_global_xy(pose, np.array([ahead_m]), np.array([0.0]))
    w, length, h = cls.size_wlh
    return Box(float(x), float(y), pose[2], length, w, GROUND_TOP_Z, GROUND_TOP_Z + h, cls.occ_class, instance)


def _observe(sensors, sim, agents: list[Box], with_instance: bool = True):
    pose = sim.ego_poses[0]
    static = [b for b in frame_boxes(sim, 0) if b.instance == 0]
    semantics, instance = voxelise(sim.layout, pose, static + agents)
    objects = object_voxels(instance)
    return sensors.observe(semantics, sim.layout, pose, objects, instance if with_instance else None)


def _level(obs, instance: int) -> int:
    return int(nt.visibility_token(float(obs.object_visibility[instance])))


def test_a_car_seen_end_on_in_the_ego_lane_is_visible_not_hidden_behind_itself(sensors, scene):
    obs = _observe(sensors, scene, [_agent(scene.ego_poses[0], 15.0, CAR, 1)])
    # its near face is a small share of its voxels: the rest is hidden by the car itself, which is
    # not occlusion (the footprint-column measure this replaces gave level 1 here)
    assert obs.object_visibility[1] > 0.9
    assert _level(obs, 1) >= 3


def test_a_car_hidden_behind_a_truck_is_level_1_and_the_truck_is_visible(sensors, scene):
    pose = scene.ego_poses[0]
    obs = _observe(sensors, scene, [_agent(pose, 12.0, TRUCK, 1), _agent(pose, 22.0, CAR, 2)])
    assert _level(obs, 1) == 4
    assert obs.object_visibility[2] < 0.1
    assert _level(obs, 2) == 1
    # with the truck gone the same car is visible: the truck, not the car's distance, hid it
    alone = _observe(sensors, scene, [_agent(pose, 22.0, CAR, 2)])
    assert _level(alone, 2) >= 3


def test_an_object_outside_every_camera_is_0(sensors, scene):
    # under the cameras, inside the ego's own footprint, which no camera looks down into
    pose = scene.ego_poses[0]
    box = _agent(pose, 0.0, AgentClass("vehicle.car", CAR.occ_class, (0.5, 0.5, 1.0), "car"), 1)
    obs = _observe(sensors, scene, [box])
    assert obs.object_visibility[1] == 0.0


def test_visibility_leaves_images_masks_and_lidar_bit_identical(sensors, scene):
    pose = scene.ego_poses[0]
    agents = [_agent(pose, 12.0, TRUCK, 1), _agent(pose, 22.0, CAR, 2)]
    with_vis = _observe(sensors, scene, agents)
    without = _observe(sensors, scene, agents, with_instance=False)
    assert without.object_visibility is None
    for a, b in zip(with_vis.images, without.images, strict=True):
        np.testing.assert_array_equal(a, b)
    for name in ("mask_camera", "mask_lidar", "camera_visible", "lidar_points_N5", "lidar_hit_voxels"):
        np.testing.assert_array_equal(getattr(with_vis, name), getattr(without, name), err_msg=name)
    assert math.isfinite(float(with_vis.object_visibility.sum()))
