"""World version 2's cameras draw beyond the voxel grid and in colours the labels do not hold: the
box intersection itself on hand cases, and a rendered frame that shows its light's state, its far
field, and labels and masks unchanged by the drawing."""

import math

import numpy as np
import pytest

from occvla.constants import EGO_LENGTH_M
from occvla.sim.drawn_boxes import DrawnBoxes, first_hits, frame_drawing
from occvla.sim.occupancy import object_voxels, voxelise
from occvla.sim.scenario import frame_boxes, simulate_scene
from occvla.sim.sensors import HAZE, HAZE_DISTANCE_M, SensorModel
from occvla.sim.traffic_control import LIGHT_RGB


def _one_box(cx, yaw=0.0, half=(1.0, 1.0, 1.0)):
    return DrawnBoxes(np.array([[cx, 0.0, 0.0]]), np.array([yaw]), np.array([half]), np.array([0]))


def test_a_ray_enters_a_box_at_its_near_face():
    origins, dirs = np.zeros((3, 3)), np.array([[1.0, 0, 0], [0, 1.0, 0], [1 / math.sqrt(2), 1 / math.sqrt(2), 0]])
    t, box, axis = first_hits(origins, dirs, _one_box(50.0), np.full(3, np.inf))
    assert t[0] == pytest.approx(49.0) and box[0] == 0 and axis[0] == 0
    assert box[1] == -1 and box[2] == -1 and np.isinf(t[1])


def test_a_box_behind_what_the_ray_hit_is_not_drawn_and_a_rotated_box_meets_its_corner():
    origin, ray = np.zeros((1, 3)), np.array([[1.0, 0, 0]])
    assert first_hits(origin, ray, _one_box(50.0), np.array([40.0]))[1][0] == -1
    t, box, _ = first_hits(origin, ray, _one_box(50.0, yaw=math.pi / 4), np.array([np.inf]))
    assert box[0] == 0 and t[0] == pytest.approx(50.0 - math.sqrt(2))


def _light_frame():
    """A causal-world frame with the light 15-45 m ahead of the ego's front bumper."""
    for scene in range(40):
        sim = simulate_scene(4, scene, 16, world_version=2)
        if sim.controls.light is None:
            continue
        for f in range(sim.num_frames):
            ahead = sim.controls.light.x - sim.ego_poses[f][0] - EGO_LENGTH_M / 2
            if 15.0 < ahead < 45.0 and abs(sim.ego_poses[f][2]) < 0.1:
                return sim, f, ahead
    raise AssertionError("no light in view in 40 scenes")


def test_the_front_camera_shows_the_light_in_its_state_and_the_far_field_while_labels_ignore_them():
    sim, f, ahead = _light_frame()
    sensors = SensorModel(112)
    semantics, instance = voxelise(sim.layout, sim.ego_poses[f], frame_boxes(sim, f))
    objects = object_voxels(instance)
    drawing = frame_drawing(sim, f)
    plain = sensors.observe(semantics, sim.layout, sim.ego_poses[f], objects)
    drawn = sensors.observe(semantics, sim.layout, sim.ego_poses[f], objects, drawing=drawing)
    assert np.array_equal(plain.mask_camera, drawn.mask_camera) and np.array_equal(plain.mask_lidar, drawn.mask_lidar)
    front = 0  # CAM_FRONT
    changed = np.any(plain.images[front] != drawn.images[front], axis=-1)
    assert changed.any()
    # the head's colour as the fog leaves it at about that distance (the camera is ~1.5 m behind the bumper)
    state = sim.light_states[f]
    fog = 1 - math.exp(-(ahead + 1.5) / HAZE_DISTANCE_M)
    expected = np.array(LIGHT_RGB[state]) * (1 - fog) + HAZE * fog
    close = np.abs(drawn.images[front].astype(float) - expected).max(axis=-1) < 30
    assert (close & changed).sum() >= 2, (state, ahead)
    # beyond the grid (> 40 m ahead) the drawn far field covers some of what was sky or bare ground
    assert len(drawing.far) > 0 and changed.sum() > (close & changed).sum()


def test_version_one_frames_draw_nothing_extra():
    sim = simulate_scene(4, 0, 4, world_version=1)
    assert frame_drawing(sim, 0) is None
