"""NAVSIM-style PDM scores, non-reactive, on logged synthetic frames: the logged ego (the "human" row),
constant velocity and standing still, each tracked by the bicycle model and scored by
`occvla.metrics.pdm_score` (issue 25, part 1). Not a test; prints one table per world version.

    .venv/bin/python benchmarks/pdm_logged.py [--scenes 40] [--frames 40] [--seed 100] [--every 2]

EP's normaliser is the logged ego's progress here (issue 25's rule-based expert is not built yet), so
the logged row's EP is 1 by construction. PDMS here is "NAVSIM-style on our world", not a NAVSIM
leaderboard number.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.drive.logged_scene import logged_plan, scoring_scene
from occvla.metrics.pdm_score import route_progress_m, score_plan
from occvla.metrics.plan_tracking import track_plan
from occvla.sim.scenario import simulate_scene

FIELDS = ("nc", "dac", "ttc", "ep", "c")


def _constant_velocity(plan: np.ndarray, speed: float) -> np.ndarray:
    return np.array([[speed * KEYFRAME_DT_S * (k + 1), 0.0] for k in range(FUTURE_STEPS)])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--every", type=int, default=2, help="score every Nth frame with a full future")
    args = ap.parse_args()
    for version in (1, 2):
        t0 = time.perf_counter()
        rows: dict[str, list] = {"logged ego": [], "constant velocity": [], "stand still": []}
        for scene in range(args.scenes):
            sim = simulate_scene(args.seed, scene, args.frames, version)
            for frame in range(0, args.frames - FUTURE_STEPS, args.every):
                plan, speed = logged_plan(sim, frame)
                context = scoring_scene(sim, frame)
                logged = track_plan(plan, speed)
                expert = route_progress_m(logged.xy_T2, context.route_xy)
                for name, candidate in (("logged ego", plan), ("constant velocity", _constant_velocity(plan, speed)),
                                        ("stand still", np.zeros((FUTURE_STEPS, 2)))):
                    rows[name].append(score_plan(track_plan(candidate, speed), context, expert))
        n = len(rows["logged ego"])
        print(f"\nworld version {version}: {args.scenes} scenes, {n} frames (seed {args.seed}), "
              f"{time.perf_counter() - t0:.0f} s")
        print("| policy | PDMS | " + " | ".join(f.upper() for f in FIELDS) + " |")
        print("|---|---|" + "---|" * len(FIELDS))
        for name, scores in rows.items():
            means = [np.mean([getattr(s, f) for s in scores]) for f in FIELDS]
            pdms = np.mean([s.pdms for s in scores])
            print(f"| {name} | {pdms:.3f} | " + " | ".join(f"{m:.3f}" for m in means) + " |")


if __name__ == "__main__":
    main()
