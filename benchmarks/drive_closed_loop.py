"""The closed-loop table of issue 25: expert, constant velocity, AD-MLP and (when given) an OccVLA
checkpoint driven on the same held-out routes of the causal world, Bench2Drive scores, NeuroNCAP on
stationary-obstacle routes, and the time per closed-loop step split into render, policy and simulation.

    .venv/bin/python benchmarks/drive_closed_loop.py --out results/drive_closed_loop --routes 20 \
        [--checkpoint runs/demo/stage3] [--world-seed 101] [--route-frames 30]

Each policy's per-route results land in OUT/<policy>/ (resumable: rerun with --resume); OUT/table.md
gathers the rows. Timings are of the machine it runs on (render is 0 for policies without cameras).
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.drive.drive_results import TABLE_HEADER, table_row
from occvla.drive.drive_run import DriveRun, run_drive
from occvla.drive.routes import draw_routes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--world-seed", type=int, default=101)
    parser.add_argument("--routes", type=int, default=20)
    parser.add_argument("--route-frames", type=int, default=30)
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    routes = draw_routes(args.world_seed, args.routes, args.route_frames)
    header = (f"World seed {args.world_seed} (world version 2), {len(routes)} routes of {args.route_frames} logged "
              f"steps; machine: {platform.processor() or platform.machine()}.")
    policies = [("expert", "expert"), ("cv", "cv"), ("admlp", "admlp")]
    if args.checkpoint is not None:
        policies.append(("occvla", str(args.checkpoint)))
    rows = []
    for folder, spec in policies:
        summary = run_drive(DriveRun(routes, spec, args.out / folder, args.resume, device=args.device), header)
        rows.append(table_row(summary))
    scenarios = {}
    for r in routes:
        scenarios[r.scenario] = scenarios.get(r.scenario, 0) + 1
    md = ["# Closed-loop driving (occvla drive)", "", header, "",
          "Routes by scenario: " + ", ".join(f"{k} {v}" for k, v in sorted(scenarios.items())), "",
          TABLE_HEADER, *rows, ""]
    write_text_atomic(args.out / "table.md", "\n".join(md))
    print("\n".join(md))
    print(json.dumps({"table": str(args.out / "table.md")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
