"""The meta-action labeller against the synthetic world's true intent (futures) and the world's own
rule applied to the past 2 s (past labels): the README's overall figures pinned, and a recall bound
for every class. The hand-made cases are in test_labeller.py."""

import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction as D
from occvla.core.meta_action import MetaAction
from occvla.core.meta_action import VelocityAction as V
from occvla.data.labeller import (
    LabellerConfig,
    label_future_meta_action,
    label_past_meta_action,
)
from occvla.sim import scenario
from occvla.sim.ego import ACCEL_MPS2, DECEL_MPS2
from occvla.sim.intent import TURN_JUDGED_BEFORE_END_STEPS, intent_at
from occvla.sim.scenario import simulate_scene

CFG = LabellerConfig()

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



# --- the past 2 s against the world's truth ---------------------------------------------------
# The world records the intent of the next 3 s only (`sim.intent.intent_at`), so the past's truth is
# its rule applied to the ego's step log over the past 2 s (the 4 steps before the frame): a turn if the
# turn arc's midpoint is passed after the middle of the first step (the past's start heading is its
# first chord's, as the future's end heading is its last chord's), else a lane change if a lane
# boundary is crossed, else stop if the ego stands or crawls for >= 2/3 of the steps (the future's 4 of
# 6: here 3 of 4); velocity is the majority of the 4 steps, as in `intent_at`.
# Measured on this world, per true class, with the turn threshold scaled up to 67.5 deg (the rule
# before): turn left 0/6, turn right 1/10; on 2 x 200 scenes (seeds 0 and 1) 0/69 and 46/219, with
# the rule now 54/69 and 215/219 (go straight 13,150 -> 13,014 of 13,200).
MIN_PAST_RECALL = {
    "velocity": {"accelerate": 0.99, "decelerate": 0.99, "maintain speed": 0.99},  # 0 / 2 / 0 missed
    "direction": {
        "go straight": 0.98,  # 786 frames, 12 missed (windows holding 30-45 deg of a turn, not its midpoint)
        "stop": 0.97,  # 47 frames, 0 missed
        "turn left": 0.8,  # 6 frames, 0 missed
        "turn right": 0.65,  # 10 frames, 3 missed
        "change lane left": 0.85,  # 7 frames, 0 missed
        "change lane right": 0.7,  # 8 frames, 2 missed (windows ending at the crossing, where the ego is tilted)
    },
}


def _truth_over_past(steps) -> MetaAction:
    direction = D.GO_STRAIGHT
    turns = [s.turn_mid for k, s in enumerate(steps)
             if s.turn_mid is not None and k + s.turn_mid_frac >= TURN_JUDGED_BEFORE_END_STEPS]
    crosses = [s.lane_cross for s in steps if s.lane_cross is not None]
    if turns:
        direction = turns[0]
    elif crosses:
        direction = crosses[0]
    elif 3 * sum(s.stopped for s in steps) >= 2 * len(steps):
        direction = D.STOP
    n_acc = sum(s.dv >= 0.5 * ACCEL_MPS2 * KEYFRAME_DT_S for s in steps)
    n_dec = sum(s.dv <= -0.5 * DECEL_MPS2 * KEYFRAME_DT_S for s in steps)
    n_keep = len(steps) - n_acc - n_dec
    if n_acc > n_dec and n_acc >= n_keep:
        velocity = V.ACCELERATE
    elif n_dec > n_acc and n_dec >= n_keep:
        velocity = V.DECELERATE
    elif n_acc == n_dec and n_acc >= n_keep:
        velocity = V.ACCELERATE if sum(s.accel for s in steps) > 0 else V.DECELERATE
    else:
        velocity = V.MAINTAIN_SPEED
    return MetaAction(velocity, direction)


def test_past_labeller_agrees_with_the_worlds_true_past(monkeypatch):
    logs = []

    def keep_the_log(log, frame):  # simulate_scene reads the truth from the ego's step log
        if frame == 0:
            logs.append(log)
        return intent_at(log, frame)

    monkeypatch.setattr(scenario, "intent_at", keep_the_log)
    hits = {"velocity": Counter(), "direction": Counter()}
    totals = {"velocity": Counter(), "direction": Counter()}
    for scene in range(AGREEMENT_SCENES):
        sim = simulate_scene(AGREEMENT_SEED, scene, AGREEMENT_FRAMES)
        log = logs[-1]
        # the world's own truth, recomputed from the kept log, is the one it recorded
        assert [intent_at(log, t) for t in (0, AGREEMENT_FRAMES - 1)] == [sim.intents[0], sim.intents[-1]]
        for t in range(HISTORY_STEPS, AGREEMENT_FRAMES):
            xy = _ego_xy(sim.ego_poses, t)
            label = label_past_meta_action(xy[t - HISTORY_STEPS : t], (xy[t] - xy[t - 1]) / KEYFRAME_DT_S, CFG)
            truth = _truth_over_past(log[t - HISTORY_STEPS : t])
            for key, got, want in (("velocity", label.velocity, truth.velocity), ("direction", label.direction, truth.direction)):
                totals[key][want.text] += 1
                hits[key][want.text] += got == want
    n = sum(totals["velocity"].values())
    assert n == AGREEMENT_SCENES * (AGREEMENT_FRAMES - HISTORY_STEPS)
    assert set(totals["direction"]) == {d.text for d in D} == set(MIN_PAST_RECALL["direction"]), totals["direction"]
    assert set(totals["velocity"]) == {v.text for v in V} == set(MIN_PAST_RECALL["velocity"]), totals["velocity"]
    report, low = [], []
    for key in ("velocity", "direction"):
        per_class = {c: f"{hits[key][c]}/{totals[key][c]}" for c in sorted(totals[key])}
        report.append(f"{key}: {sum(hits[key].values()) / n:.3f} overall; per class {per_class}")
        low += [f"{key} {c}: {hits[key][c]}/{totals[key][c]} < {bound}" for c, bound in MIN_PAST_RECALL[key].items()
                if hits[key][c] < bound * totals[key][c]]
    assert not low, "\n".join([*low, *report])
    print("\npast labeller vs the world's true past over", n, "frames:\n  " + "\n  ".join(report))
