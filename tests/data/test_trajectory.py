import math

import numpy as np
import pytest

from occvla.data.errors import BadFrameError
from occvla.data.trajectory import EgoPose, ego_window


def _poses(positions_xy, yaw, dt_us=500_000):
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    return [EgoPose(f"pose{i}", 1_000_000 + i * dt_us, (float(x), float(y), 0.0), q)
            for i, (x, y) in enumerate(positions_xy)]


def test_window_is_in_the_current_ego_frame_for_a_rotated_accelerating_ego():
    # Heading +90 deg (facing global +y), accelerating at 2 m/s^2 from 4 m/s.
    a, v0, dt, yaw = 2.0, 4.0, 0.5, math.pi / 2
    s = [v0 * (i * dt) + 0.5 * a * (i * dt) ** 2 for i in range(12)]
    poses = _poses([(100.0, 50.0 + si) for si in s], yaw)
    tokens = [f"s{i}" for i in range(12)]
    window = ego_window(poses, 5, tokens)
    expected_history = [[s[i] - s[5], 0.0] for i in range(1, 5)]
    np.testing.assert_allclose(window.history_T2, expected_history, atol=1e-9)
    np.testing.assert_allclose(window.future_T2, [[s[i] - s[5], 0.0] for i in range(6, 12)], atol=1e-9)
    assert window.future_valid_T.all()
    np.testing.assert_allclose(window.velocity_2, [(s[5] - s[4]) / dt, 0.0], atol=1e-9)
    np.testing.assert_allclose(window.acceleration_2, [a, 0.0], atol=1e-9)


def test_future_validity_marks_waypoints_past_the_scene_end():
    poses = _poses([(i * 5.0, 0.0) for i in range(8)], 0.0)
    window = ego_window(poses, 5, [f"s{i}" for i in range(8)])
    assert window.future_valid_T.tolist() == [True, True, False, False, False, False]
    np.testing.assert_allclose(window.future_T2[:2], [[5, 0], [10, 0]])
    np.testing.assert_array_equal(window.future_T2[2:], 0.0)


def test_history_before_the_scene_start_is_zero_and_flagged():
    # 5 m per 0.5 s key frame along x: 10 m/s.
    poses = _poses([(i * 5.0, 0.0) for i in range(12)], 0.0)
    tokens = [f"s{i}" for i in range(12)]
    first = ego_window(poses, 0, tokens)
    assert first.history_valid_T.tolist() == [False] * 4
    np.testing.assert_array_equal(first.history_T2, 0.0)
    # No past pose: velocity and acceleration are unknown (zero), never a forward difference.
    np.testing.assert_array_equal(first.velocity_2, 0.0)
    np.testing.assert_array_equal(first.acceleration_2, 0.0)
    assert first.future_valid_T.all()
    second = ego_window(poses, 1, tokens)
    assert second.history_valid_T.tolist() == [False, False, False, True]
    np.testing.assert_allclose(second.history_T2, [[0, 0], [0, 0], [0, 0], [-5, 0]])
    np.testing.assert_allclose(second.velocity_2, [10.0, 0.0])
    np.testing.assert_array_equal(second.acceleration_2, 0.0)  # needs two past intervals
    third = ego_window(poses, 2, tokens)
    assert third.history_valid_T.tolist() == [False, False, True, True]
    np.testing.assert_allclose(third.history_T2[2:], [[-10, 0], [-5, 0]])
    np.testing.assert_allclose(third.acceleration_2, [0.0, 0.0], atol=1e-9)
    assert ego_window(poses, 4, tokens).history_valid_T.all()


def test_non_finite_pose_in_the_window_names_the_pose_and_frame():
    poses = _poses([(i * 5.0, 0.0) for i in range(12)], 0.0)
    bad = poses[7]
    poses[7] = EgoPose(bad.token, bad.timestamp_us, (float("nan"), 0.0, 0.0), bad.rotation_wxyz)
    tokens = [f"s{i}" for i in range(12)]
    with pytest.raises(BadFrameError, match=r"s5: ego_pose pose7 has non-finite"):
        ego_window(poses, 5, tokens)
    # A frame whose window (4 back, 6 ahead) does not reach the bad pose is unaffected.
    poses = _poses([(i * 5.0, 0.0) for i in range(12)], 0.0)
    poses[11] = EgoPose("pose11", poses[11].timestamp_us, (float("inf"), 0.0, 0.0), poses[11].rotation_wxyz)
    assert ego_window(poses, 4, tokens).future_valid_T.all()
    with pytest.raises(BadFrameError, match="ego_pose pose11"):
        ego_window(poses, 5, tokens)


def test_acceleration_from_the_third_key_frame_on():
    # From rest at 2 m/s^2: key frame 2 has two past intervals, so its acceleration is known.
    poses = _poses([(0.5 * 2.0 * (i * 0.5) ** 2, 0.0) for i in range(12)], 0.0)
    window = ego_window(poses, 2, [f"s{i}" for i in range(12)])
    np.testing.assert_allclose(window.acceleration_2, [2.0, 0.0], atol=1e-9)


def test_a_rotation_with_no_zero_component_is_a_rotation_and_an_all_zero_one_is_refused():
    # A general orientation: every quaternion component non-zero (yaw 30 deg, with roll and pitch).
    q = (0.9437, 0.1277, 0.0747, 0.2958)
    tokens = [f"s{i}" for i in range(12)]
    windows = []
    for sign in (1, -1):  # -q is the same rotation
        poses = [EgoPose(f"pose{i}", 1_000_000 + i * 500_000, (i * 5.0, 0.0, 0.0), tuple(sign * v for v in q))
                 for i in range(12)]
        windows.append(ego_window(poses, 5, tokens))
    np.testing.assert_allclose(windows[0].future_T2, windows[1].future_T2, atol=1e-9)
    poses[6] = EgoPose("pose6", poses[6].timestamp_us, poses[6].translation, (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(BadFrameError, match="s5: ego_pose pose6 has an all-zero rotation"):
        ego_window(poses, 5, tokens)


def test_a_pose_not_later_than_the_one_before_names_both():
    poses = _poses([(i * 5.0, 0.0) for i in range(12)], 0.0)
    poses[5] = EgoPose("pose5", poses[4].timestamp_us, poses[5].translation, poses[5].rotation_wxyz)
    with pytest.raises(BadFrameError, match=r"ego_pose pose5 is not later than ego_pose pose4 \(dt = 0.0 s\)"):
        ego_window(poses, 5, [f"s{i}" for i in range(12)])


def test_the_scene_s_first_pose_is_checked_by_the_windows_that_read_it():
    poses = _poses([(i * 5.0, 0.0) for i in range(12)], 0.0)
    poses[0] = EgoPose("pose0", poses[0].timestamp_us, (float("nan"), 0.0, 0.0), poses[0].rotation_wxyz)
    with pytest.raises(BadFrameError, match=r"s2: ego_pose pose0 has non-finite"):
        ego_window(poses, 2, [f"s{i}" for i in range(12)])
