"""How learnable is the synthetic world's meta action from what one frame shows? A classifier given the
simulator's true *visible* one-frame state (lead gap and class, posted limit, the light's colour, a
stop sign, pedestrians on the zebra, the intersection and the lane's arrow, lane-change room; no
speeds, no timers) against one given the ego state only (its motion over the past 2 s and the past
meta action, what the prompt gives), on scenes held out by scene (5-fold GroupKFold). Not a test.

    .venv/bin/python benchmarks/labeller_ceiling.py --world-version 2 --scenes 400 --frames 40 [--out FILE.json]

Rows (velocity / direction accuracy, the velocity classes' recall):
- majority: the train folds' most frequent class;
- visible one frame: the frame's visible state (`scenario_causal.causal_features`; version 1: its
  `scenario._features` without the ego's speed);
- visible, distances as flags: every distance replaced by "within 40 m" (does the decision depend on
  3D distance, which only occupancy-like perception gives?);
- ego state only; visible + ego speed (a reference: the prompt carries no speed).
Also the class balance, the share of turns / lane changes / stops, and how often the 3 s future's
velocity action equals the past 2 s one (persistence).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.model_selection import GroupKFold

from occvla.constants import HISTORY_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction, VelocityAction
from occvla.data.labeller import LabellerConfig, label_past_meta_action
from occvla.sim.scenario import simulate_scene
from occvla.sim.scenario_causal import DISTANCE_FEATURES

FOLDS = 5
NEAR_M = 40.0  # the "distances as flags" variant: within this range or not
V1_DISTANCES = ("lead_gap", "to_crosswalk", "to_intersection", "stop_distance")


def _ego_xy(poses, t):
    x0, y0, yaw = poses[t]
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.array([[x, y] for x, y, _ in poses]) - [x0, y0]
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], axis=1)


def _ego_state(poses, t, cfg) -> tuple[list[float], int]:
    """What the ego knows without looking (as prepare gives it), and the past velocity action."""
    xy = _ego_xy(poses, t)
    v = (xy[t] - xy[t - 1]) / KEYFRAME_DT_S
    v_prev = (xy[t - 1] - xy[t - 2]) / KEYFRAME_DT_S
    yaw_rate = math.atan2(v[1], v[0]) - math.atan2(v_prev[1], v_prev[0]) if np.linalg.norm(v_prev) > 0.5 else 0.0
    past = label_past_meta_action(xy[t - HISTORY_STEPS : t], v, cfg)
    history = xy[t - HISTORY_STEPS : t].ravel().tolist()
    return [*v.tolist(), *((v - v_prev) / KEYFRAME_DT_S).tolist(), yaw_rate, float(past.velocity),
            float(past.direction), *history], int(past.velocity)


def collect(world_version: int, scenes: int, frames: int, seed: int) -> dict:
    cfg = LabellerConfig()
    rows = []
    for scene in range(scenes):
        sim = simulate_scene(seed, scene, frames, world_version=world_version)
        for t in range(HISTORY_STEPS, frames):
            feats = dict(sim.features[t])
            speed = feats.pop("ego_speed", sim.ego_speeds[t])
            ego, past_velocity = _ego_state(sim.ego_poses, t, cfg)
            rows.append({"scene": scene, "visible": feats, "ego": ego, "speed": speed, "past_velocity": past_velocity,
                         "velocity": int(sim.intents[t].velocity), "direction": int(sim.intents[t].direction)})
    return {"rows": rows}


def _flagged(feats: dict, distances: tuple[str, ...]) -> list[float]:
    return [float(abs(v) < NEAR_M) if k in distances else v for k, v in feats.items()]


def _cv_accuracy(x: np.ndarray, y: np.ndarray, groups: np.ndarray) -> tuple[float, dict[int, float]]:
    pred = np.empty_like(y)
    for train, test in GroupKFold(FOLDS).split(x, y, groups):
        clf = HistGradientBoostingClassifier(max_iter=150, max_depth=4, l2_regularization=1.0, random_state=0)
        pred[test] = clf.fit(x[train], y[train]).predict(x[test])
    recall = {int(c): float(np.mean(pred[y == c] == c)) for c in np.unique(y)}
    return float(np.mean(pred == y)), recall


def _majority(y: np.ndarray, groups: np.ndarray) -> float:
    hits = 0
    for train, test in GroupKFold(FOLDS).split(y, y, groups):
        hits += int(np.sum(y[test] == np.bincount(y[train]).argmax()))
    return hits / len(y)


def evaluate(data: dict, world_version: int) -> dict:
    rows = data["rows"]
    groups = np.array([r["scene"] for r in rows])
    y = {k: np.array([r[k] for r in rows]) for k in ("velocity", "direction")}
    distances = DISTANCE_FEATURES if world_version == 2 else V1_DISTANCES
    inputs = {
        "visible one frame": np.array([list(r["visible"].values()) for r in rows]),
        "visible, distances as flags": np.array([_flagged(r["visible"], distances) for r in rows]),
        "ego state only": np.array([r["ego"] for r in rows]),
        "visible + ego speed": np.array([[*r["visible"].values(), r["speed"]] for r in rows]),
    }
    table = {"majority": {k: _majority(v, groups) for k, v in y.items()}}
    for name, x in inputs.items():
        entry = {}
        for target, labels in y.items():
            acc, recall = _cv_accuracy(x, labels, groups)
            entry[target] = acc
            if target == "velocity":
                entry["velocity_recall"] = {VelocityAction(c).text: r for c, r in recall.items()}
        table[name] = entry
        print(f"  {name}: velocity {entry['velocity']:.1%} direction {entry['direction']:.1%} "
              f"recall {', '.join(f'{k} {v:.0%}' for k, v in entry['velocity_recall'].items())}", flush=True)
    vel = Counter(VelocityAction(int(v)).text for v in y["velocity"])
    dirs = Counter(DirectionAction(int(d)).text for d in y["direction"])
    n = len(rows)
    persistence = float(np.mean([r["past_velocity"] == r["velocity"] for r in rows]))
    return {"frames": n, "scenes": int(groups.max()) + 1, "table": table,
            "velocity_share": {k: v / n for k, v in vel.items()}, "direction_share": {k: v / n for k, v in dirs.items()},
            "non_straight_share": 1 - dirs.get(DirectionAction.GO_STRAIGHT.text, 0) / n,
            "persistence_future_equals_past": persistence}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world-version", type=int, default=2, choices=(1, 2))
    ap.add_argument("--scenes", type=int, default=400)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args()
    t0 = time.perf_counter()
    data = collect(args.world_version, args.scenes, args.frames, args.seed)
    print(f"world version {args.world_version}: simulated {args.scenes} scenes x {args.frames} frames in "
          f"{time.perf_counter() - t0:.0f} s; {len(data['rows'])} frames with a 2 s history", flush=True)
    result = evaluate(data, args.world_version)
    result.update(world_version=args.world_version, seed=args.seed, frames_per_scene=args.frames)
    print("velocity share:", ", ".join(f"{k} {v:.1%}" for k, v in result["velocity_share"].items()))
    print("direction share:", ", ".join(f"{k} {v:.1%}" for k, v in result["direction_share"].items()))
    print(f"turns + lane changes + stop: {result['non_straight_share']:.1%}; "
          f"future velocity = past: {result['persistence_future_equals_past']:.1%}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
