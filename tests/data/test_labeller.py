"""The meta-action labeller on hand-made trajectories and bad input; its agreement with the synthetic
world's true intent is test_labeller_agreement.py's."""

import dataclasses
import math

import numpy as np
import pytest

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction as D
from occvla.core.meta_action import VelocityAction as V
from occvla.data.labeller import (
    MIN_PAST_STEPS_FOR_PAST_ACTION,
    LabellerConfig,
    _lane_offset,
    label_future_meta_action,
    label_past_meta_action,
    past_meta_action_or_unknown,
)

CFG = LabellerConfig()
T = np.arange(1, FUTURE_STEPS + 1) * KEYFRAME_DT_S


def _straight(v0, a):
    s = v0 * T + 0.5 * a * T**2
    return np.stack([s, np.zeros_like(s)], axis=1)


def _arc(speed, radius, side):
    theta = speed * T / radius
    return np.stack([radius * np.sin(theta), side * radius * (1 - np.cos(theta))], axis=1)


def test_kinematics_by_hand():
    assert label_future_meta_action(_straight(10, 0), [10, 0], CFG).velocity == V.MAINTAIN_SPEED
    assert label_future_meta_action(_straight(5, 1.0), [5, 0], CFG).velocity == V.ACCELERATE
    assert label_future_meta_action(_straight(10, -1.5), [10, 0], CFG).velocity == V.DECELERATE
    assert label_future_meta_action(_straight(10, 0), [10, 0], CFG).direction == D.GO_STRAIGHT
    assert label_future_meta_action(np.zeros((6, 2)), [0, 0], CFG).direction == D.STOP
    assert label_future_meta_action(_arc(5, 7, +1), [5, 0], CFG).direction == D.TURN_LEFT
    assert label_future_meta_action(_arc(5, 7, -1), [5, 0], CFG).direction == D.TURN_RIGHT
    # a gentle curve (18 deg over 3 s) is not a turn, and with the map it is not a lane change either
    curve = _arc(10, 86, +1)
    lane = {"lane_id": "curve", "centerline_xy": np.vstack([[-10.0, 0.0], [0.0, 0.0], _arc(10.5, 86, +1)]).tolist()}
    assert label_future_meta_action(curve, [10, 0], CFG, lanes=[lane]).direction == D.GO_STRAIGHT


def _lane_change(x_T, y_T, tilt_deg):
    """Road-frame path rotated into an ego frame whose heading is tilted by tilt_deg."""
    c, s = math.cos(math.radians(-tilt_deg)), math.sin(math.radians(-tilt_deg))
    return np.stack([c * x_T - s * y_T, s * x_T + c * y_T], axis=1)


def test_lane_change_also_when_the_window_starts_inside_it():
    x = 10 * T
    full = 3.5 * (1 - np.cos(np.pi * np.clip(T / 2.5, 0, 1))) / 2
    assert label_future_meta_action(_lane_change(x, full, 0), [10, 0], CFG).direction == D.CHANGE_LANE_LEFT
    assert label_future_meta_action(_lane_change(x, -full, 0), [10, 0], CFG).direction == D.CHANGE_LANE_RIGHT
    # starting just past the boundary crossing: heading tilted ~12 deg left of the road
    u = np.clip((T + 1.0) / 2.5, 0, 1)
    y = 3.5 * (1 - np.cos(np.pi * u)) / 2 - 3.5 * (1 - np.cos(np.pi * 0.4)) / 2
    tilt = math.degrees(math.atan(3.5 * math.pi / (2 * 25) * math.sin(math.pi * 0.4)))
    fut = _lane_change(x, y, tilt)
    vel = _lane_change(np.array([-5.0]), np.array([-0.9]), tilt)[0] / -KEYFRAME_DT_S * -1
    assert label_future_meta_action(fut, vel, CFG).direction == D.CHANGE_LANE_LEFT
    # with a map, the lane direction is the road direction
    lane_y = -(3.5 * (1 - np.cos(np.pi * 0.4)) / 2)
    lanes = [{"centerline_xy": _lane_change(np.array([-50.0, 50.0]), np.array([lane_y, lane_y]), tilt).tolist()}]
    assert label_future_meta_action(fut, vel, CFG, lanes=lanes).direction == D.CHANGE_LANE_LEFT


def test_past_labeller_reads_only_the_history():
    history = _arc(5, 7, +1)[:HISTORY_STEPS]  # a left turn ending at the current frame ...
    theta = 5 * HISTORY_STEPS * KEYFRAME_DT_S / 7
    c, s = math.cos(-theta), math.sin(-theta)
    rel = history - np.array([7 * math.sin(theta), 7 * (1 - math.cos(theta))])
    hist = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], axis=1)  # ... in the current ego frame
    hist = np.vstack([np.array([[c * -7 * math.sin(theta) - s * -7 * (1 - math.cos(theta)),
                                 s * -7 * math.sin(theta) + c * -7 * (1 - math.cos(theta))]]), hist[:-1]])
    assert label_past_meta_action(hist, [5, 0], CFG).direction == D.TURN_LEFT
    past_t = -np.arange(HISTORY_STEPS, 0, -1) * KEYFRAME_DT_S  # -2.0 ... -0.5 s
    cruising = np.stack([8 * past_t, np.zeros(HISTORY_STEPS)], axis=1)
    assert label_past_meta_action(cruising, [8, 0], CFG) == label_future_meta_action(_straight(8, 0), [8, 0], CFG)
    braking = np.stack([6 * past_t + 0.5 * -1.5 * past_t**2, np.zeros(HISTORY_STEPS)], axis=1)  # v(0) = 6, a = -1.5
    assert label_past_meta_action(braking, [6, 0], CFG).velocity == V.DECELERATE
    assert label_past_meta_action(np.zeros((HISTORY_STEPS, 2)), [0, 0], CFG).direction == D.STOP


def test_past_action_near_a_scene_start_uses_the_available_past_or_is_unknown():
    past_t = -np.arange(HISTORY_STEPS, 0, -1) * KEYFRAME_DT_S
    braking = np.stack([6 * past_t + 0.5 * -1.5 * past_t**2, np.zeros(HISTORY_STEPS)], axis=1)
    full = np.ones(HISTORY_STEPS, dtype=bool)
    assert past_meta_action_or_unknown(braking, full, [6, 0], CFG) == label_past_meta_action(braking, [6, 0], CFG)
    # Two real steps (the third key frame of a scene), the older ones padded with zeros.
    two = np.array([False, False, True, True])
    padded = np.where(two[:, None], braking, 0.0)
    assert past_meta_action_or_unknown(padded, two, [6, 0], CFG) == label_past_meta_action(braking[2:], [6, 0], CFG)
    assert MIN_PAST_STEPS_FOR_PAST_ACTION == 2
    one = np.array([False, False, False, True])
    assert past_meta_action_or_unknown(np.where(one[:, None], braking, 0.0), one, [6, 0], CFG) is None
    assert past_meta_action_or_unknown(np.zeros((HISTORY_STEPS, 2)), ~full, [0, 0], CFG) is None


def test_bad_input_and_config_are_clear_errors():
    bad = _straight(10, 0)
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="future_xy_T2"):
        label_future_meta_action(bad, [10, 0], CFG)
    for bad_shape in ((6, 3), (6, 1), (12,), (6, 2, 1)):
        with pytest.raises(ValueError, match="future_xy_T2"):
            label_future_meta_action(np.zeros(bad_shape), [10, 0], CFG)
    with pytest.raises(ValueError, match="velocity_xy"):
        label_future_meta_action(_straight(10, 0), [np.inf, 0], CFG)
    with pytest.raises(ValueError, match="turn_heading_deg"):
        LabellerConfig(turn_heading_deg=-5)
    with pytest.raises(ValueError, match="stop_distance_m"):
        LabellerConfig(stop_distance_m=float("nan"))
    with pytest.raises(ValueError, match="stop_distance_m"):
        LabellerConfig(stop_distance_m=0)  # > 0: a zero threshold would make nothing a stop
    for centreline in ([[0, 0]], [[0], [10]], [[0, 0, 0], [10, 0, 0]], [[[0], [0]], [[10], [0]]], [[0, 0], [10, np.nan]]):
        with pytest.raises(ValueError, match="centerline_xy"):
            label_future_meta_action(_straight(10, 0), [10, 0], CFG, lanes=[{"lane_id": "x", "centerline_xy": centreline}])
    with pytest.raises(ValueError, match="future_xy_T2"):
        label_future_meta_action(np.zeros((0, 2)), [10, 0], CFG)  # no future point at all
    with pytest.raises(ValueError, match="history_xy_T2"):
        label_past_meta_action(np.zeros((1, 2)), [10, 0], CFG)  # one past point: no step
    with pytest.raises(ValueError, match="turn_heading_deg"):
        LabellerConfig(turn_heading_deg=180)  # a U-turn cannot be the threshold


@pytest.mark.filterwarnings("error")  # one step is read without dividing by its zero steps of change
def test_short_future_at_the_end_of_a_scene():
    assert label_future_meta_action(_straight(10, 0)[:1], [10, 0], CFG).velocity == V.MAINTAIN_SPEED
    assert label_future_meta_action(_straight(10, 0)[:3], [10, 0], CFG).direction == D.GO_STRAIGHT
    # Two steps show a change of speed: 5 then 8 m/s.
    assert label_future_meta_action(np.array([[2.5, 0], [6.5, 0]]), [5, 0], CFG).velocity == V.ACCELERATE


def _along_x(*points):
    return np.array(points, dtype=np.float64)


def test_each_threshold_counts_once_it_is_reached():
    # Values chosen so that the measured quantity equals the threshold exactly in floating point.
    # Speeds 10 -> 11.25 m/s over 2.5 s: +0.5 m/s^2; 10 -> 8.75: -0.5 m/s^2.
    cfg = LabellerConfig(accelerate_mps2=0.5, decelerate_mps2=0.5)
    faster = _along_x([5, 0], [10, 0], [15, 0], [20, 0], [25, 0], [30.625, 0])
    slower = _along_x([5, 0], [10, 0], [15, 0], [20, 0], [25, 0], [29.375, 0])
    assert label_future_meta_action(faster, [10, 0], cfg).velocity == V.ACCELERATE
    assert label_future_meta_action(slower, [10, 0], cfg).velocity == V.DECELERATE
    # A last chord at 45 deg (atan2(5, 5) is exactly 45 deg): a turn at a 45 deg threshold; with the turn
    # threshold above it, a heading change of exactly lane_change_max_heading_deg is still a lane change.
    bend = _along_x([5, 0], [10, 0], [15, 0], [20, 0], [25, 0], [30, 5])
    assert label_future_meta_action(bend, [10, 0], LabellerConfig(turn_heading_deg=45)).direction == D.TURN_LEFT
    wide = LabellerConfig(turn_heading_deg=60, lane_change_max_heading_deg=45)
    assert label_future_meta_action(bend, [10, 0], wide).direction == D.CHANGE_LANE_LEFT
    # Exactly lane_change_offset_m across (both ends aligned with the road).
    shift = _along_x([5, 0], [10, 0.875], [15, 1.75], [20, 1.75], [25, 1.75], [30, 1.75])
    assert label_future_meta_action(shift, [10, 0], CFG).direction == D.CHANGE_LANE_LEFT
    # A lane change to the left by less than a metre, with a threshold below a metre.
    small_shift = shift * [1, 0.75 / 1.75]
    assert label_future_meta_action(small_shift, [10, 0], LabellerConfig(lane_change_offset_m=0.5)).direction == \
        D.CHANGE_LANE_LEFT
    # The default limit of a lane change's heading change, 20 deg (the synthetic ego stays under it):
    # 2.1 m across, ending 19.5 deg off the start heading, is a lane change; 20.5 deg is not.
    for end_deg, direction in ((19.5, D.CHANGE_LANE_LEFT), (20.5, D.GO_STRAIGHT)):
        rise = 5 * math.tan(math.radians(end_deg))
        swerve = _along_x([5, 0], [10, 1], [15, 2], [20, 2], [25, 2], [30, 2 + rise])
        assert label_future_meta_action(swerve, [10, 0], CFG).direction == direction, end_deg
    # Exactly stop_distance_m travelled is not a stop.
    creep = _along_x([0.25, 0], [0.5, 0], [0.75, 0], [1.0, 0], [1.25, 0], [1.5, 0])
    assert label_future_meta_action(creep, [0.5, 0], CFG).direction == D.GO_STRAIGHT


def _lane_change_frames(speed_mps, duration_s, width_m, started_s_ago):
    """A lane change on a straight road (a half-cosine across `width_m` in `duration_s`, +y left) seen
    from its current ego frame, which is tilted by the manoeuvre: (history T x 2, future T x 2, velocity)."""
    t = np.arange(-HISTORY_STEPS, FUTURE_STEPS + 1) * KEYFRAME_DT_S

    def lateral(t):
        return width_m * (1 - np.cos(np.pi * np.clip((t + started_s_ago) / duration_s, 0, 1))) / 2

    yaw = math.atan2((lateral(1e-4) - lateral(-1e-4)) / 2e-4, speed_mps)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = speed_mps * t, lateral(t) - lateral(0.0)
    xy = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)
    now = HISTORY_STEPS
    return xy[:now], xy[now + 1:], (xy[now] - xy[now - 1]) / KEYFRAME_DT_S


# --- the rules' details, each case pinning one (mutation testing found them unpinned) -----------
def test_a_window_inside_a_lane_change_is_read_across_the_road_not_across_the_tilted_ego():
    # 1 s into a 3 s lane change of a whole lane: 2.6 m of it remain, and the ego is tilted ~9 deg left.
    _, future, velocity = _lane_change_frames(8, 3.0, 3.5, started_s_ago=1.0)
    assert label_future_meta_action(future, velocity, CFG).direction == D.CHANGE_LANE_LEFT
    # 1.25 s into one: the past 2 s moved 1.3 m, under half a lane, and never to the right.
    history, _, velocity = _lane_change_frames(9, 3.0, 3.5, started_s_ago=1.25)
    assert label_past_meta_action(history, velocity, CFG).direction == D.GO_STRAIGHT


def _chords(headings_deg, length_m=10.0):
    headings = np.radians(headings_deg)
    return np.cumsum(np.stack([length_m * np.cos(headings), length_m * np.sin(headings)], axis=1), axis=0)


def test_a_weave_with_no_aligned_end_is_read_in_the_frame_of_the_smaller_displacement():
    # Headings alternate by 10 deg: under neither end's heading do all chords lie on one side, so
    # neither end is the road direction. The displacement across is 0.35 m in the start frame and 3.5 m
    # in the end frame; the other weave, 4.1 m in the start frame and 0.9 m in the end frame.
    assert label_future_meta_action(_chords([5, -5, 5, -5, 5, -3]), [20, 0], CFG).direction == D.GO_STRAIGHT
    assert label_future_meta_action(_chords([8, -2, 8, -2, 8, 3]), [20, 0], CFG).direction == D.GO_STRAIGHT


def test_a_creeping_start_ignores_the_direction_of_its_velocity():
    # 0.2 m/s at the start (below MIN_SPEED_FOR_HEADING_MPS): its direction is noise, so the frame's own
    # heading is the reference; then 2 m/s^2 into a lane change to the right that moves 2.1 m.
    t = T
    lateral = -3.5 * (1 - np.cos(np.pi * np.clip((t - 1.0) / 3.5, 0, 1))) / 2
    future = np.stack([0.2 * t + t**2, lateral], axis=1)
    for direction_deg in (0, 45, 90):
        velocity = 0.2 * np.array([math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))])
        assert label_future_meta_action(future, velocity, CFG).direction == D.CHANGE_LANE_RIGHT, direction_deg


def test_thresholds_scale_to_a_shorter_window():
    # The past 2 s at 0.6 m/s: 1.2 m, more than the 1.0 m that 1.5 m over 3 s scales to.
    crawl = np.stack([[-1.2, -0.9, -0.6, -0.3], np.zeros(HISTORY_STEPS)], axis=1)
    assert label_past_meta_action(crawl, [0.6, 0], CFG).direction == D.GO_STRAIGHT


def test_a_heading_change_beyond_120_deg_keeps_its_side():
    # A 160 deg left turn over 3 s (a U-turn, radius 5 m): headings wrap over a full circle.
    angles = np.radians(160) * T / T[-1]
    u_turn = np.stack([5 * np.sin(angles), 5 * (1 - np.cos(angles))], axis=1)
    assert label_future_meta_action(u_turn, [5 * np.radians(160) / 3, 0], CFG).direction == D.TURN_LEFT


@pytest.mark.parametrize("speed, duration, width, started, direction", [
    (10, 2.0, 3.5, 0.25, D.CHANGE_LANE_LEFT),  # ends inside the window, aligned with the road
    (7, 3.5, 3.5, 0.5, D.CHANGE_LANE_LEFT),  # still turning back at the window's end
    (11, 3.5, -3.5, 0.75, D.CHANGE_LANE_RIGHT),
])
def test_a_lane_change_under_way_is_one(speed, duration, width, started, direction):
    # The start is tilted; under the end's heading either all chords lie on one side or they do not.
    _, future, velocity = _lane_change_frames(speed, duration, width, started_s_ago=started)
    assert label_future_meta_action(future, velocity, CFG).direction == direction


def test_a_slow_start_above_the_noise_speed_uses_its_velocity_direction():
    # Pulling out at 1.2 m/s (above MIN_SPEED_FOR_HEADING_MPS) at 2.75 m/s^2, 0.45 s into a 4 s lane change
    # to the left: the velocity's direction (the chord before the window) tells which end bends.
    t = np.arange(-1, FUTURE_STEPS + 1) * KEYFRAME_DT_S
    lateral = 3.5 * (1 - np.cos(np.pi * np.clip((t + 0.45) / 4.0, 0, 1))) / 2
    along = 1.2 * t + 0.5 * 2.75 * np.maximum(t, 0) ** 2
    yaw = math.atan2(3.5 * np.pi / 8.0 * math.sin(np.pi * 0.45 / 4.0), 1.2)
    dx, dy = along, lateral - lateral[1]
    xy = np.stack([math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy], axis=1)
    velocity = (xy[1] - xy[0]) / KEYFRAME_DT_S
    assert 1.0 < np.linalg.norm(velocity) < 1.5
    assert label_future_meta_action(xy[2:], velocity, CFG).direction == D.CHANGE_LANE_LEFT


def test_a_standing_step_has_no_heading():
    # The ego stood still for the first step of its past, then turned left by 100 deg into the current
    # frame: the turn starts at the first step that moves (a zero step's atan2 would say 0 deg).
    angles = np.linspace(-math.radians(100), 0, HISTORY_STEPS)
    arc = np.stack([6 * np.sin(angles), 6 * (1 - np.cos(angles))], axis=1)
    history = np.vstack([arc[:1], arc[:-1]])
    assert np.allclose(history[0], history[1])
    assert label_past_meta_action(history, [5, 0], CFG).direction == D.TURN_LEFT


def test_two_steps_measure_the_bend_between_their_two_chords():
    # A future at a scene's end: 2 chords of 10 m at 8 then 12 deg, the start moving along the first.
    # The end bends (4 deg), the start does not (it continues its velocity): the start is the road
    # direction, across which the path moves 3.5 m.
    velocity = [20 * math.cos(math.radians(8)), 20 * math.sin(math.radians(8))]
    assert label_future_meta_action(_chords([8, 12]), velocity, CFG).direction == D.CHANGE_LANE_LEFT
    # A past of 2 steps (a scene's third key frame): at -12 deg, then straight into the current frame.
    # The start bends, the end does not: the current frame is the road, and the ego moved 2.1 m right.
    history = np.vstack([[0.0, 0.0], _chords([-12])]) - _chords([-12, 0])[-1]
    assert np.allclose(history[-1], [-10, 0])
    assert label_past_meta_action(history, [20, 0], CFG).direction == D.CHANGE_LANE_RIGHT


@pytest.mark.filterwarnings("error")
def test_the_lateral_move_across_a_densely_sampled_centreline_is_exact():
    # Centreline points every 0.7 m along y = 2: each point projects inside a segment shorter than 1 m;
    # the ego starts 0.4 m right of the centreline and ends 0.3 m left of it, both within a metre of it.
    x = np.arange(0, 20.01, 0.7)
    centreline = np.stack([x, np.full_like(x, 2.0)], axis=1)
    start, end = np.array([0.35, 1.6]), np.array([10.35, 2.3])
    assert _lane_offset([{"lane_id": "dense", "centerline_xy": centreline.tolist()}], start, end) == pytest.approx(0.7, abs=1e-9)
    # Map polylines repeat points: a zero-length segment changes nothing (and divides by nothing).
    repeated = np.insert(centreline, 5, centreline[5], axis=0)
    assert _lane_offset([{"lane_id": "repeated", "centerline_xy": repeated.tolist()}], start, end) == pytest.approx(0.7, abs=1e-9)
    # A lane at 30 deg sampled every 5 m: from 0.35 m left of it to 0.35 m right of it.
    along, left = np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)]), np.array([-0.5, math.cos(math.pi / 6)])
    oblique = {"lane_id": "oblique", "centerline_xy": [(along * 5 * i).tolist() for i in range(5)]}
    assert _lane_offset([oblique], along * 2 + left * 0.35, along * 8 - left * 0.35) == pytest.approx(-0.7, abs=1e-9)


# --- survivors of the cosmic-ray run of session 3 (results/mutation/survivors.md), one case each -----
def test_a_flat_list_of_lane_coordinates_is_refused_naming_the_field():
    # [x0, y0, x1, y1] (a flattened polyline) and a bare number: not (N, 2), refused as such rather than
    # failing on a missing second axis.
    for centreline in ([0, 0, 10, 0], 5.0):
        with pytest.raises(ValueError, match=r"centerline_xy must be \(N >= 2, 2\)"):
            label_future_meta_action(_straight(10, 0), [10, 0], CFG, lanes=[{"lane_id": "x", "centerline_xy": centreline}])


def test_turn_heading_deg_is_accepted_below_180_and_refused_from_180_up():
    # A wrapped heading change is at most 180 deg: a threshold of 180 or more would silently turn every
    # turn into something else. Just below it is a valid (if extreme) threshold.
    assert LabellerConfig(turn_heading_deg=179.5).turn_heading_deg == 179.5
    for too_large in (180, 200, 360):
        with pytest.raises(ValueError, match="turn_heading_deg must be < 180"):
            LabellerConfig(turn_heading_deg=too_large)


def test_a_labeller_config_cannot_be_changed_once_validated():
    # The thresholds are checked once, when the config is made; one changed afterwards (and the one
    # config prepare hands to every frame) would skip that check.
    config = LabellerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.turn_heading_deg = 200.0
    assert config == LabellerConfig()


def test_a_one_degree_wobble_of_the_last_chord_leaves_an_in_lane_drift_going_straight():
    # 15 m/s, drifting 1.05 m left inside the lane (chords at 3 deg), the last chord 1 deg to the right
    # (chord noise). Under the start heading (the road: the ego moved along its velocity) the drift is
    # under half a lane; under the end's, tilted 1 deg, 45 m ahead reads 0.8 m more, 1.83 m: a lane change.
    # The start is the road only if a chord 1 deg across it counts as aligned (aligned_tolerance_deg).
    drift = _chords([0, 3, 3, 3, 0, -1], length_m=7.5)
    assert drift[-1] == pytest.approx([44.968, 1.047], abs=1e-3)
    assert label_future_meta_action(drift, [15, 0], CFG).direction == D.GO_STRAIGHT


def test_a_crossing_lane_is_measured_to_its_end_not_to_its_extension():
    # The ego drives straight, 0.2 m right of its lane's centreline; a crossing lane starts 8 m to its
    # left and runs away from it. The crossing lane's nearest point to the ego is its first point, 8 m
    # off: its line, extended back, passes through the ego, but the lane is not there. So the ego's own
    # lane is the nearest, and the drive goes straight (measured across the crossing lane, 30 m right).
    x = np.arange(-20, 60.1, 5.0)
    own = {"lane_id": "own", "centerline_xy": np.stack([x, np.full_like(x, 0.2)], axis=1).tolist()}
    crossing = {"lane_id": "crossing", "centerline_xy": [[0.0, 8.0], [0.0, 20.0], [0.0, 32.0]]}
    assert _lane_offset([crossing, own], np.zeros(2), _straight(10, 0)[-1]) == pytest.approx(0.0, abs=1e-12)
    assert label_future_meta_action(_straight(10, 0), [10, 0], CFG, lanes=[crossing, own]).direction == D.GO_STRAIGHT



def _steady_turn(speed_mps, rate_deg_s, side, times_s):
    """Points of a steady turn (speed, yaw rate) at the given times, in the ego frame of time 0."""
    omega = math.radians(rate_deg_s)
    radius = speed_mps / omega
    theta = omega * np.asarray(times_s, dtype=np.float64)
    return np.stack([radius * np.sin(theta), side * radius * (1 - np.cos(theta))], axis=1)


@pytest.mark.parametrize("rate_deg_s", [20, 25, 30])
@pytest.mark.parametrize("side, direction", [(+1, D.TURN_LEFT), (-1, D.TURN_RIGHT)], ids=["left", "right"])
def test_a_steady_turn_reads_as_a_turn_over_its_past_2_s_as_over_its_next_3_s(rate_deg_s, side, direction):
    # 8 m/s at a steady 20-30 deg/s: 60-90 deg over the next 3 s, 40-60 deg over the past 2 s. A shorter
    # window turns proportionally less, so the turn threshold scales down with it (45 -> 30 deg over
    # 2 s), as the stop distance does; scaled up (67.5 deg, the rule before) the past read "go straight".
    future = _steady_turn(8, rate_deg_s, side, T)
    past = _steady_turn(8, rate_deg_s, side, -np.arange(HISTORY_STEPS, 0, -1) * KEYFRAME_DT_S)
    assert label_future_meta_action(future, [8, 0], CFG).direction == direction
    assert label_past_meta_action(past, [8, 0], CFG).direction == direction
    # The same at a scene's end: a 3-step future (1.5 s, 30-45 deg) reads the turn against 22.5 deg.
    assert label_future_meta_action(future[:3], [8, 0], CFG).direction == direction


def test_a_gentle_curve_is_not_a_turn_over_the_past_2_s_either():
    # 18 deg over 3 s (the curve of test_kinematics_by_hand), 12 deg over 2 s (10.5 deg from the first
    # chord): under the 30 deg the turn threshold scales to. (Without a map, the past has none, the
    # curve's 2 m of bow may read as a lane change: the map-free rule's known limit on curved roads.)
    past = _steady_turn(10, 6, +1, -np.arange(HISTORY_STEPS, 0, -1) * KEYFRAME_DT_S)
    assert label_past_meta_action(past, [10, 0], CFG).direction not in (D.TURN_LEFT, D.TURN_RIGHT)



@pytest.mark.parametrize("width, direction", [(3.5, D.CHANGE_LANE_LEFT), (-3.5, D.CHANGE_LANE_RIGHT)], ids=["left", "right"])
def test_a_slow_lane_change_over_the_past_2_s_is_one_though_its_first_chord_is_over_20_deg_off(width, direction):
    # A 2.5 s lane change at 5.5 m/s that ended 0.5 s ago: the past's first chord is 21.5 deg off the
    # current (aligned) heading, over the 20 deg ceiling of a 3 s window. Over 2 s the ceiling keeps its
    # scaling up (30 deg, the turn threshold there): measured, unscaled it loses 15 of 219 past lane
    # changes of the synthetic world for 11 of 13,200 straight frames, scaled down most of them.
    history, _, velocity = _lane_change_frames(5.5, 2.5, width, started_s_ago=3.0)
    first_chord = history[1] - history[0]
    assert abs(math.degrees(math.atan2(first_chord[1], first_chord[0]))) == pytest.approx(21.5, abs=0.1)
    assert label_past_meta_action(history, velocity, CFG).direction == direction


@pytest.mark.parametrize("lane_y", [0.0, 0.3], ids=["on-the-centreline", "0.3-m-right-of-it"])
def test_a_straight_drive_into_a_lane_from_before_its_first_point_goes_straight(lane_y):
    # The ego drives straight at 10 m/s along a lane (points every 5 m) that starts 5 m ahead of it. Its
    # lateral offset is measured across the lane's line, not as the distance to the first point (5 m,
    # longitudinal gap included: the rule before read a 5 m move right on the centreline, whose cross
    # product is 0, and a 4.7 m move left 0.3 m right of it).
    x = np.arange(5, 60.1, 5.0)
    lane = {"lane_id": "ahead", "centerline_xy": np.stack([x, np.full_like(x, lane_y)], axis=1).tolist()}
    assert _lane_offset([lane], np.zeros(2), _straight(10, 0)[-1]) == pytest.approx(0.0, abs=1e-12)
    assert label_future_meta_action(_straight(10, 0), [10, 0], CFG, lanes=[lane]).direction == D.GO_STRAIGHT
    # ... and off its far end: a lane ending 10 m before the window's end (the rule before: 10 m left on
    # the centreline, 9.7 m right 0.3 m right of it).
    x = np.arange(-20, 20.1, 5.0)
    short = {"lane_id": "ending", "centerline_xy": np.stack([x, np.full_like(x, lane_y)], axis=1).tolist()}
    assert _lane_offset([short], np.zeros(2), _straight(10, 0)[-1]) == pytest.approx(0.0, abs=1e-12)
    assert label_future_meta_action(_straight(10, 0), [10, 0], CFG, lanes=[short]).direction == D.GO_STRAIGHT
    # A real lane change from before the lane's first point is still one (1.8 m across its line).
    shifted = _straight(10, 0) + [0, 0]
    shifted[2:, 1] = [0.9, 1.8, 1.8, 1.8]
    assert _lane_offset([lane], np.zeros(2), shifted[-1]) == pytest.approx(1.8, abs=1e-12)
    assert label_future_meta_action(shifted, [10, 0], CFG, lanes=[lane]).direction == D.CHANGE_LANE_LEFT


def test_repeated_first_points_of_a_lane_still_give_its_direction():
    # A map polyline that repeats its first point: the zero-length segment has no direction, so the
    # offset of an ego before the lane is measured across the first real segment.
    for centreline in ([[5.0, 0.3], [5.0, 0.3], [10.0, 0.3], [40.0, 0.3]], [[5.0, 0.3], [5.0, 0.3], [40.0, 0.3]]):
        lane = {"lane_id": "repeated", "centerline_xy": centreline}
        assert _lane_offset([lane], np.zeros(2), _straight(10, 0)[-1]) == pytest.approx(0.0, abs=1e-12), centreline
