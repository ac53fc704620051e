"""The closed-loop table of issue 25: expert, constant velocity, AD-MLP and (when given) an OccVLA
checkpoint driven on the same held-out routes of several causal world seeds, Bench2Drive scores as
mean ± sd over the seeds, NeuroNCAP on stationary-obstacle routes, and the time per closed-loop step
split into render, policy and simulation.

    .venv/bin/python benchmarks/drive_closed_loop.py --out results/drive_closed_loop \
        --world-seeds 101 102 103 --routes 10 --obstacle-routes 2 [--checkpoint runs/demo/stage3] \
        [--runs runs/drive_closed_loop] [--resume]

Per seed: the first --routes routes of its scenes, then --obstacle-routes stationary-obstacle routes
from the scenes after them (the world's ego steers around most blockers, so a plain draw holds few).
Each policy's per-route results land in RUNS/<policy>/seed<S>/ (resumable with --resume); OUT gets
table.md and summary.json. Timings are of the machine it runs on (render is 0 without cameras).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.drive.drive_run import DriveRun, run_drive
from occvla.drive.drive_seeds import SEEDS_TABLE_HEADER, seeds_row, summarise_seeds
from occvla.drive.routes import STATIONARY_OBSTACLE, Route, draw_routes


def seed_routes(seed: int, routes: int, obstacle_routes: int, frames: int) -> list[Route]:
    plain = draw_routes(seed, routes, frames)
    if obstacle_routes == 0:
        return plain
    after = plain[-1].scene_index + 1  # no scene twice
    return plain + draw_routes(seed, obstacle_routes, frames, after, STATIONARY_OBSTACLE)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="table.md and summary.json")
    parser.add_argument("--runs", type=Path, default=Path("runs/drive_closed_loop"), help="per-route results")
    parser.add_argument("--world-seeds", type=int, nargs="+", default=[101, 102, 103])
    parser.add_argument("--routes", type=int, default=10, help="plain routes per seed")
    parser.add_argument("--obstacle-routes", type=int, default=2, help="stationary-obstacle routes per seed")
    parser.add_argument("--route-frames", type=int, default=30)
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    if 0 in args.world_seeds:
        parser.error("--world-seeds: 0 is the demo's training world; closed-loop routes are held out")
    started = time.perf_counter()
    routes = {seed: seed_routes(seed, args.routes, args.obstacle_routes, args.route_frames) for seed in args.world_seeds}
    policies = [("expert", "expert"), ("cv", "cv"), ("admlp", "admlp")]
    if args.checkpoint is not None:
        policies.append(("occvla", str(args.checkpoint)))
    summaries = []
    for folder, spec in policies:
        by_seed = {}
        for seed, seed_list in routes.items():
            header = (f"World seed {seed} (world version 2), {len(seed_list)} routes of {args.route_frames} logged "
                      f"steps ({args.obstacle_routes} of them stationary-obstacle routes); policy {spec}.")
            by_seed[seed] = run_drive(DriveRun(seed_list, spec, args.runs / folder / f"seed{seed}", args.resume,
                                               device=args.device), header)
        summaries.append(summarise_seeds(by_seed[args.world_seeds[0]].policy, by_seed))
    scenarios = Counter(r.scenario for seed_list in routes.values() for r in seed_list)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores"
    header = (f"World seeds {', '.join(map(str, args.world_seeds))} (world version 2, held out: the demo trains on "
              f"seed 0); per seed {args.routes} routes from scene 0 plus {args.obstacle_routes} stationary-obstacle "
              f"routes, {args.route_frames} logged steps (0.5 s) each; machine: {machine}; "
              f"wall time {time.perf_counter() - started:.0f} s.")
    md = ["# Closed-loop driving (occvla drive), mean ± sd over world seeds", "", header, "",
          "Routes by scenario (all seeds): " + ", ".join(f"{k} {v}" for k, v in sorted(scenarios.items())), "",
          SEEDS_TABLE_HEADER, *map(seeds_row, summaries), "",
          "DS: driving score (route completion x infraction penalties, Bench2Drive), per route then averaged per "
          "seed; the ± is the sd of the seeds' means (ddof 1). NeuroNCAP: 0-5 on stationary-obstacle routes. "
          "Per-route results and failure lists: " + str(args.runs) + "/<policy>/seed<S>/summary.md.", ""]
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "table.md", "\n".join(md))
    write_text_atomic(args.out / "summary.json", json.dumps({
        "header": header, "world_seeds": args.world_seeds, "route_frames": args.route_frames,
        "routes": {str(seed): [r.route_id for r in seed_list] for seed, seed_list in routes.items()},
        "scenarios": dict(scenarios), "policies": [s.to_json() for s in summaries]}, indent=1))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
