"""Time the demo pipeline phase by phase, and extrapolate the training phases to other step counts.

    .venv/bin/python benchmarks/bench_demo.py --out /tmp/demo_bench                # the defaults (make demo)
    .venv/bin/python benchmarks/bench_demo.py --out /tmp/d --steps-per-stage 4 --extrapolate 16 50

Prints, per phase, wall seconds and this process's CPU seconds (all threads). On a shared machine
the wall clock depends on the other load; the CPU seconds are what the phase costs. For each training
stage the wall time is split into optimizer steps and the rest (model build, stage-3 cache,
validation, checkpoint), so a phase at K steps is estimated as rest + K x (seconds per step).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from occvla.experiments.demo import run_demo
from occvla.experiments.demo_config import DemoConfig
from occvla.experiments.demo_report import PHASE_OF_STAGE, step_split
from occvla.experiments.pipeline_config import WorldConfig


def main() -> int:
    defaults = DemoConfig()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps-per-stage", type=int, default=defaults.steps_per_stage)
    parser.add_argument("--scenes", type=int, default=defaults.world.scenes)
    parser.add_argument("--frames-per-scene", type=int, default=defaults.world.frames_per_scene)
    parser.add_argument("--extrapolate", type=int, nargs="*", default=[], help="step counts to estimate")
    args = parser.parse_args()
    config = DemoConfig(steps_per_stage=args.steps_per_stage,
                        world=WorldConfig(scenes=args.scenes, frames_per_scene=args.frames_per_scene))
    state = run_demo(args.out, config, overwrite=True, echo=lambda line: print(line, file=sys.stderr))
    print(f"cpus available: {len(os.sched_getaffinity(0))}, load average at the end: {os.getloadavg()}")
    print(f"{'phase':<10} {'wall s':>8} {'CPU s':>8}")
    for p in state.phases:
        print(f"{p.name:<10} {p.seconds:8.1f} {p.cpu_seconds:8.1f}")
    total_wall = sum(p.seconds for p in state.phases)
    print(f"{'total':<10} {total_wall:8.1f} {sum(p.cpu_seconds for p in state.phases):8.1f}")
    phase_wall = {p.name: p.seconds for p in state.phases}
    splits = {key: step_split(result, phase_wall[PHASE_OF_STAGE[key]]) for key, result in state.stage_results.items()}
    print(f"{'stage':<10} {'s/step':>8} {'rest s':>8}")
    for key, (per_step, rest) in splits.items():
        print(f"{key:<10} {per_step:8.2f} {rest:8.1f}")
    fixed = total_wall - sum(per_step * config.steps(key) for key, (per_step, _) in splits.items())
    for steps in args.extrapolate:
        estimate = fixed + sum(per_step * steps for per_step, _ in splits.values())
        print(f"estimated wall at {steps} steps per stage (same load): {estimate:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
