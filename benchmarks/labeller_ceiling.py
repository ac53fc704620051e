"""How learnable is the synthetic world's intent? A classifier given the true visible scene
features (what the 6 images show: lead gap and speed, free lanes, crosswalk, arrows, ...) against
one given the ego state only (speed, acceleration, yaw rate, past meta action). Not a test;
prints velocity / direction accuracy on held-out scenes.

    .venv/bin/python benchmarks/labeller_ceiling.py [--scenes 100] [--frames 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.metrics import balanced_accuracy_score

from occvla.constants import HISTORY_STEPS, KEYFRAME_DT_S
from occvla.data.labeller import LabellerConfig, label_past_meta_action
from occvla.sim.scenario import simulate_scene

VAL_EVERY = 5  # every 5th scene is held out


def _ego_xy(poses, t):
    x0, y0, yaw = poses[t]
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.array([[x, y] for x, y, _ in poses]) - [x0, y0]
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], axis=1)


def _ego_state(poses, t, cfg) -> list[float]:
    """What the ego knows without looking: its own motion over the past 2 s (as prepare gives it)."""
    xy = _ego_xy(poses, t)
    v = (xy[t] - xy[t - 1]) / KEYFRAME_DT_S
    v_prev = (xy[t - 1] - xy[t - 2]) / KEYFRAME_DT_S
    yaw_rate = math.atan2(v[1], v[0]) - math.atan2(v_prev[1], v_prev[0]) if np.linalg.norm(v_prev) > 0.5 else 0.0
    past = label_past_meta_action(xy[t - HISTORY_STEPS : t], v, cfg)
    history = xy[t - HISTORY_STEPS : t].ravel().tolist()
    return [*v.tolist(), *((v - v_prev) / KEYFRAME_DT_S).tolist(), yaw_rate, float(past.velocity),
            float(past.direction), *history]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = LabellerConfig()
    t0 = time.perf_counter()
    rows = {"train": [], "val": []}
    for scene in range(args.scenes):
        sim = simulate_scene(args.seed, scene, args.frames)
        split = "val" if scene % VAL_EVERY == 0 else "train"
        for t in range(HISTORY_STEPS, args.frames):
            feats = sim.features[t]
            rows[split].append((list(feats.values()), _ego_state(sim.ego_poses, t, cfg),
                                int(sim.intents[t].velocity), int(sim.intents[t].direction)))
    print(f"simulated {args.scenes} scenes in {time.perf_counter() - t0:.1f} s: "
          f"{len(rows['train'])} train / {len(rows['val'])} val frames")
    names = list(simulate_scene(args.seed, 0, 2).features[0])
    print("scene features:", ", ".join(names))
    for target, col in (("velocity", 2), ("direction", 3)):
        y_tr = np.array([r[col] for r in rows["train"]])
        y_va = np.array([r[col] for r in rows["val"]])
        majority = np.mean(y_va == np.bincount(y_tr).argmax())
        out = [f"{target}: majority class {majority:.1%}"]
        for label, idx in (("scene features + ego state", None), ("ego state only", 1)):
            def x(split, idx=idx):
                return np.array([(r[0] + r[1]) if idx is None else r[1] for r in rows[split]])
            clf = HistGradientBoostingClassifier(max_iter=100, random_state=0).fit(x("train"), y_tr)
            pred = clf.predict(x("val"))
            # balanced accuracy (mean per-class recall): "straight" dominates plain accuracy
            out.append(f"{label} {np.mean(pred == y_va):.1%} (balanced {balanced_accuracy_score(y_va, pred):.1%})")
        print(" | ".join(out))


if __name__ == "__main__":
    main()
