"""`occvla demo --out RUN`: the whole pipeline on the embedded synthetic default, in one process, with a
report; see `occvla.experiments.demo` (phases, run folder) and `occvla.experiments.pipeline` (the steps).

Exit status: 0 done (RUN/report.md written); 2 refused or failed with a message naming the cause.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from occvla.experiments.demo_config import DemoConfig, DemoDriveSettings
from occvla.experiments.pipeline_config import (
    BatchConfig,
    EvalSettings,
    StageBudget,
    WorldConfig,
    add_base_arguments,
)

# (attribute of DemoConfig, flag stem, name in the help)
_STAGE_FLAGS = (("vqvae", "vqvae", "VQ-VAE"), ("stage1", "stage-1", "stage 1"),
                ("stage2", "stage-2", "stage 2"), ("stage3", "stage-3", "stage 3"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = DemoConfig()
    parser.add_argument("--out", required=True, type=Path, help="run directory (created)")
    parser.add_argument("--scenes", type=int, default=d.world.scenes)
    parser.add_argument("--frames-per-scene", type=int, default=d.world.frames_per_scene)
    parser.add_argument("--steps-per-stage", type=int, default=d.steps_per_stage,
                        help="every stage trains this many steps (0: the per-stage counts)")
    for attr, flag, name in _STAGE_FLAGS:
        budget = getattr(d, attr)
        parser.add_argument(f"--{flag}-steps", dest=f"{attr}_steps", type=int, default=budget.steps,
                            help=f"{name} optimizer steps")
        parser.add_argument(f"--{flag}-lr", dest=f"{attr}_lr", type=float, default=budget.lr,
                            help=f"{name} peak learning rate (0: the named stage config's)")
    parser.add_argument("--image-size", type=int, default=d.world.image_size)
    parser.add_argument("--world-version", type=int, choices=(1, 2), default=d.world.world_version,
                        help="the synthetic world's version (1: the rule world of sessions 1-7; 2: the causal world)")
    parser.add_argument("--val-fraction", type=float, default=d.world.val_fraction, help="share of the scenes that are val")
    parser.add_argument("--seed", type=int, default=d.world.seed)
    parser.add_argument("--global-batch-size", type=int, default=d.batch.global_size)
    parser.add_argument("--micro-batch-size", type=int, default=d.batch.micro_size)
    parser.add_argument("--eval-max-frames", type=int, default=d.eval.max_frames, help="0: the whole val split")
    parser.add_argument("--eval-max-questions", type=int, default=d.eval.max_questions)
    parser.add_argument("--eval-pictures", type=int, default=d.eval.pictures)
    parser.add_argument("--workers", type=int, default=d.world.workers, help="synth processes")
    parser.add_argument("--drive-routes", type=int, default=d.drive.routes,
                        help="closed-loop routes after the evaluation (0: skip the drive phase)")
    parser.add_argument("--drive-route-frames", type=int, default=d.drive.route_frames,
                        help="logged 0.5 s steps a closed-loop route covers")
    parser.add_argument("--drive-max-steps", type=int, default=d.drive.max_steps,
                        help="closed-loop steps a route may take (its time limit)")
    parser.add_argument("--drive-world-seed", type=int, default=d.drive.world_seed,
                        help="the held-out causal world the routes are drawn from")
    parser.add_argument("--cot-repeats", type=int, default=d.cot_repeats,
                        help="stages 1-2 list each frame's CoT this many times beside its questions")
    add_base_arguments(parser, d.base, "the base stage 1 starts from and whose VQ-VAE stage 2 uses",
                       "start from random weights and train the VQ-VAE here (the demo before the base)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    stages = {attr: StageBudget(steps=getattr(args, f"{attr}_steps"), lr=getattr(args, f"{attr}_lr"))
              for attr, _, _ in _STAGE_FLAGS}
    return DemoConfig(
        world=WorldConfig(scenes=args.scenes, frames_per_scene=args.frames_per_scene, image_size=args.image_size,
                          seed=args.seed, workers=args.workers, world_version=args.world_version,
                          val_fraction=args.val_fraction),
        steps_per_stage=args.steps_per_stage, **stages, cot_repeats=args.cot_repeats, base=args.base,
        batch=BatchConfig(global_size=args.global_batch_size, micro_size=args.micro_batch_size),
        eval=EvalSettings(max_frames=args.eval_max_frames, max_questions=args.eval_max_questions,
                          pictures=args.eval_pictures),
        drive=DemoDriveSettings(routes=args.drive_routes, route_frames=args.drive_route_frames,
                                max_steps=args.drive_max_steps, world_seed=args.drive_world_seed),
    )


def run(args: argparse.Namespace) -> int:
    # Imported here, not above: `occvla demo --help` should not load torch.
    from occvla.experiments.demo import PhaseError, run_demo

    try:
        run_demo(args.out, config_from_args(args), overwrite=args.overwrite)
    except (PhaseError, ValueError, FileExistsError) as exc:
        print(f"occvla demo: error: {exc}", file=sys.stderr)
        return 2
    return 0
