"""The meta-action labeller: hand-made trajectories, bad input, and agreement with the synthetic
world's true intent: the README's overall figures pinned, and a recall bound for every class."""

import math
import re
from collections import Counter
from pathlib import Path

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
from occvla.sim.scenario import simulate_scene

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


# --- agreement with the world's true intent ----------------------------------------------------
# Seed 7: a world in which all six directions occur (seed 11, used before, has no left turn, so the
# per-class report never covered one).
AGREEMENT_SCENES, AGREEMENT_FRAMES, AGREEMENT_SEED = 24, 40, 7
# The README's "Labeller vs the world's true intent" row quotes these (percent, one decimal); the
# test fails when the labeller's agreement moves, so the row cannot go stale.
README_AGREEMENT_PCT = {"velocity": 99.6, "direction": 98.9}
README = Path(__file__).resolve().parents[2] / "README.md"
# Recall per true class, each just under what this world measures (the count it allows to be missed
# in a comment). Overall agreement alone hides the small classes: go straight is 705 of 792 frames.
MIN_RECALL = {
    "velocity": {"accelerate": 0.99, "decelerate": 0.99, "maintain speed": 0.99},  # 0 / 2 / 1 missed
    "direction": {
        "go straight": 0.99,  # 705 frames, 0 missed
        "stop": 0.9,  # 45 frames, 3 missed (creeping starts and ends of a stop)
        "turn left": 0.85,  # 8 frames, 1 missed
        "turn right": 0.75,  # 17 frames, 4 missed (windows that hold little more than half a turn)
        "change lane left": 0.85,  # 8 frames, 1 missed
        "change lane right": 0.85,  # 9 frames, 0 missed
    },
}


def _ego_xy(poses, t):
    """Positions of all key frames in the ego frame of key frame t (as prepare computes them)."""
    x0, y0, yaw = poses[t]
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.array([[round(x, 6), round(y, 6)] for x, y, _ in poses]) - [round(x0, 6), round(y0, 6)]
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], axis=1)


def _lanes_in_ego(lanes, pose):
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for lane in lanes:
        p = np.asarray(lane["centerline_xy"]) - [x0, y0]
        out.append({**lane, "centerline_xy": np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], 1).tolist()})
    return out


@pytest.mark.parametrize("with_map", [False, True], ids=["map-free", "map-aware"])
def test_labeller_agrees_with_the_worlds_true_intent(with_map):
    hits = {"velocity": Counter(), "direction": Counter()}
    totals = {"velocity": Counter(), "direction": Counter()}
    for scene in range(AGREEMENT_SCENES):
        sim = simulate_scene(AGREEMENT_SEED, scene, AGREEMENT_FRAMES)
        lanes = sim.layout.lanes()
        for t in range(1, AGREEMENT_FRAMES - FUTURE_STEPS):
            xy = _ego_xy(sim.ego_poses, t)
            label = label_future_meta_action(xy[t + 1 : t + 1 + FUTURE_STEPS], (xy[t] - xy[t - 1]) / KEYFRAME_DT_S, CFG,
                                             lanes=_lanes_in_ego(lanes, sim.ego_poses[t]) if with_map else None)
            truth = sim.intents[t]
            for key, got, want in (("velocity", label.velocity, truth.velocity), ("direction", label.direction, truth.direction)):
                totals[key][want.text] += 1
                hits[key][want.text] += got == want
    n = sum(totals["velocity"].values())
    assert n >= 700
    # every class occurs, so each has a recall
    assert set(totals["direction"]) == {d.text for d in D} == set(MIN_RECALL["direction"]), totals["direction"]
    assert set(totals["velocity"]) == {v.text for v in V} == set(MIN_RECALL["velocity"]), totals["velocity"]
    report, low = [], []
    for key in ("velocity", "direction"):
        overall = sum(hits[key].values()) / n
        per_class = {c: f"{hits[key][c]}/{totals[key][c]}" for c in sorted(totals[key])}
        report.append(f"{key}: {overall:.3f} overall; per class {per_class}")
        low += [f"{key} {c}: {hits[key][c]}/{totals[key][c]} < {bound}" for c, bound in MIN_RECALL[key].items()
                if hits[key][c] < bound * totals[key][c]]
    assert not low, "\n".join([*low, *report])
    measured = {key: round(100 * sum(hits[key].values()) / n, 1) for key in hits}
    assert measured == README_AGREEMENT_PCT, report
    v, d = README_AGREEMENT_PCT["velocity"], README_AGREEMENT_PCT["direction"]
    row = re.search(r"^\| Labeller vs the world's true intent \|(.*)$", README.read_text(), re.M)
    assert row and f"velocity {v} %, direction {d} %" in row.group(1), row
    print(f"\nlabeller ({'map-aware' if with_map else 'map-free'}) vs true intent over", n, "frames:\n  "
          + "\n  ".join(report))
