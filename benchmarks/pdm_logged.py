"""NAVSIM-style PDM scores, non-reactive, on logged synthetic frames (issue 25, parts 1-2): the rule-based
expert (the ceiling; privileged), the logged ego (the "human" row), constant velocity and standing
still, each tracked by the bicycle model and scored by `occvla.metrics` on worlds 1 and 2. Not a test.

    .venv/bin/python benchmarks/pdm_logged.py [--scenes 6] [--frames 20] [--seed 100] [--out results/pdm_logged]

Two tables per world, never merged: PDMS (NAVSIM v1: NC, DAC, TTC, EP, C) and EPDMS (NAVSIM v2: NC, DAC,
DDC, TLC, EP, TTC, LK, HC, EC, with the human filter). EP is normalised by the best of the expert's
and the row's own progress (the expert's counts only where it passes the multiplicative checks), so
the expert's EP is 1 by construction. The human filter applies to every row but the logged ego's own,
which is reported unfiltered (filtered by itself it would pass every sub-score it fails). Every scoreable frame of a scene is scored in order, so that EC
(this plan against the same policy's plan one key frame earlier) is defined on all but each scene's
first frame. PDMS here is "NAVSIM-style on our world", not a NAVSIM leaderboard number.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.drive.expert import expert_plan
from occvla.drive.logged_scene import logged_history, logged_plan, scoring_scene
from occvla.metrics.epdms import EPDMSubScores, human_filtered, score_plan_extended
from occvla.metrics.pdm_score import PDMSubScores, score_plan
from occvla.metrics.plan_tracking import TrackedStates, track_plan
from occvla.sim.scenario import simulate_scene

POLICIES = ("expert", "logged ego (human)", "constant velocity", "stand still")
V1_FIELDS = ("nc", "dac", "ttc", "ep", "c")
V2_FIELDS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


def _constant_velocity(speed: float) -> np.ndarray:
    return np.array([[speed * KEYFRAME_DT_S * (k + 1), 0.0] for k in range(FUTURE_STEPS)])


def score_world(version: int, scenes: int, frames: int, seed: int) -> dict:
    v1: dict[str, list[PDMSubScores]] = {p: [] for p in POLICIES}
    v2: dict[str, list[EPDMSubScores]] = {p: [] for p in POLICIES}
    t0 = time.perf_counter()
    for scene in range(scenes):
        sim = simulate_scene(seed, scene, frames, version)
        previous: dict[str, TrackedStates | None] = {p: None for p in POLICIES}
        for frame in range(frames - FUTURE_STEPS):
            context, history = scoring_scene(sim, frame), logged_history(sim, frame)
            plan, speed = logged_plan(sim, frame)
            expert = expert_plan(context, speed)
            states = {
                "expert": expert.best.states,
                "logged ego (human)": track_plan(plan, speed),
                "constant velocity": track_plan(_constant_velocity(speed), speed),
                "stand still": track_plan(np.zeros((FUTURE_STEPS, 2)), speed),
            }
            # EP's normaliser: the expert's progress where it passes each version's multiplicative checks
            expert_v2 = score_plan_extended(states["expert"], context, expert.best.progress_m, history)
            norm_v1 = expert.normaliser_progress_m
            norm_v2 = expert.best.progress_m if expert_v2.multiplicative > 0 else 0.0
            human = score_plan_extended(states["logged ego (human)"], context, norm_v2, history,
                                        previous["logged ego (human)"])
            for name, tracked in states.items():
                v1[name].append(score_plan(tracked, context, norm_v1))
                raw = human if name == "logged ego (human)" else score_plan_extended(
                    tracked, context, norm_v2, history, previous[name])
                # the human row is reported unfiltered: filtered by itself, it would pass whatever it fails
                v2[name].append(raw if name == "logged ego (human)" else human_filtered(raw, human))
                previous[name] = tracked
    n = len(v1["expert"])
    return {
        "world_version": version, "scenes": scenes, "frames_per_scene": frames, "seed": seed, "scored_frames": n,
        "seconds": round(time.perf_counter() - t0, 1),
        "pdms": {p: {"PDMS": _mean([s.pdms for s in v1[p]]), **{f.upper(): _mean([getattr(s, f) for s in v1[p]])
                                                                   for f in V1_FIELDS}} for p in POLICIES},
        "epdms": {p: {"EPDMS": _mean([s.epdms for s in v2[p]]), **{f.upper(): _mean([getattr(s, f) for s in v2[p]])
                                                                     for f in V2_FIELDS},
                      "EC frames": sum(s.ec is not None for s in v2[p])} for p in POLICIES},
    }


def _mean(values: list) -> float:
    defined = [v for v in values if v is not None]
    return round(float(np.mean(defined)), 4) if defined else float("nan")


def _table(rows: dict[str, dict], title: str) -> str:
    keys = list(next(iter(rows.values())))
    lines = [title, "", "| policy | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for name, row in rows.items():
        cells = [f"{row[k]:.3f}" if isinstance(row[k], float) else str(row[k]) for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--frames", type=int, default=20, help="frames per scene (the last 6 have no full future)")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("results/pdm_logged"))
    args = ap.parse_args()
    if args.frames <= FUTURE_STEPS:
        raise ValueError(f"--frames must exceed {FUTURE_STEPS} (a scored frame needs a 3 s future)")
    worlds = [score_world(v, args.scenes, args.frames, args.seed) for v in (1, 2)]
    md = ["# NAVSIM-style PDM scores on logged synthetic frames (non-reactive)", "",
          "Produced by `benchmarks/pdm_logged.py`; NAVSIM-style on our world, not a NAVSIM leaderboard number. "
          "PDMS (v1) and EPDMS (v2, human-filtered) are separate scores. EP is normalised by the expert "
          "(privileged, rule-based), whose EP is therefore 1. EC is averaged over the frames that have a "
          "previous plan (each scene's first frame has none). The human filter applies to every EPDMS row but "
          "the logged ego's, which is unfiltered.", ""]
    for w in worlds:
        head = (f"world version {w['world_version']}: {w['scenes']} scenes x {w['frames_per_scene']} frames, "
                f"{w['scored_frames']} scored frames, seed {w['seed']}, {w['seconds']} s")
        md += [f"## {head}", "", _table(w["pdms"], "PDMS (v1)"), "", _table(w["epdms"], "EPDMS (v2)"), ""]
    text = "\n".join(md)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pdm_logged.json").write_text(json.dumps(worlds, indent=2) + "\n")
    (args.out / "pdm_logged.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
