"""`occvla ablation --out DIR`: the paper's ablation (occupancy supervision x ego history) on one
synthetic world, several seeds, the same budget per variant; see `occvla.experiments.ablation`.

Exit status: 0 done (DIR/ablation.md and DIR/ablation.json written); 2 refused or failed with a
message naming the cause.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from occvla.experiments.ablation_config import AblationConfig
from occvla.experiments.pipeline_config import add_base_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = AblationConfig()
    parser.add_argument("--out", required=True, type=Path, help="experiment directory (created, or reused "
                        "when it holds an ablation with the same config)")
    parser.add_argument("--scenes", type=int, default=d.scenes)
    parser.add_argument("--frames-per-scene", type=int, default=d.frames_per_scene)
    parser.add_argument("--image-size", type=int, default=d.image_size)
    parser.add_argument("--world-seed", type=int, default=d.world_seed)
    parser.add_argument("--world-version", type=int, choices=(1, 2), default=d.world_version,
                        help="synth's world (1: the rule world; 2: the causal world)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(d.seeds), help="training seeds")
    parser.add_argument("--model-preset", default=d.model_preset)
    parser.add_argument("--vqvae-steps", type=int, default=d.vqvae_steps)
    parser.add_argument("--stage1-steps", type=int, default=d.stage1_steps)
    parser.add_argument("--stage2-steps", type=int, default=d.stage2_steps)
    parser.add_argument("--stage3-steps", type=int, default=d.stage3_steps)
    parser.add_argument("--stage1-lr", type=float, default=d.stage1_lr, help="0: the named stage config's")
    parser.add_argument("--stage2-lr", type=float, default=d.stage2_lr, help="0: the named stage config's")
    parser.add_argument("--stage3-lr", type=float, default=d.stage3_lr, help="0: the named stage config's")
    parser.add_argument("--cot-repeats", type=int, default=d.cot_repeats,
                        help="stages 1-2 list each frame's CoT this many times beside its questions")
    parser.add_argument("--global-batch-size", type=int, default=d.global_batch_size)
    parser.add_argument("--micro-batch-size", type=int, default=d.micro_batch_size)
    parser.add_argument("--occ-loss-weight", type=float, default=d.occ_loss_weight,
                        help="lambda of the with-occupancy variants (the others use 0)")
    parser.add_argument("--eval-max-frames", type=int, default=d.eval_max_frames, help="0: the whole val split")
    parser.add_argument("--eval-max-questions", type=int, default=d.eval_max_questions)
    parser.add_argument("--workers", type=int, default=d.workers, help="synth processes")
    parser.add_argument("--drive-routes", type=int, default=d.drive_routes,
                        help="closed-loop routes per evaluation (0: no closed loop; PDMS is scored either way)")
    parser.add_argument("--drive-route-frames", type=int, default=d.drive_route_frames,
                        help="logged steps per route")
    parser.add_argument("--drive-max-steps", type=int, default=d.drive_max_steps,
                        help="closed-loop steps (0.5 s) a route is cut at")
    parser.add_argument("--drive-world-seed", type=int, default=d.drive_world_seed,
                        help="the causal world the routes are drawn from (held out: not --world-seed)")
    add_base_arguments(parser, d.base, "the base every seed's stage 1 starts from and whose VQ-VAE stage 2 "
                       "uses (--vqvae-steps unused)", "every seed from random weights, its VQ-VAE trained for --vqvae-steps")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")


def run(args: argparse.Namespace) -> int:
    # Imported here, not above: `occvla ablation --help` should not load torch.
    from occvla.data.errors import OutOfSpaceError
    from occvla.experiments.ablation import run_ablation

    try:
        config = AblationConfig(
            scenes=args.scenes, frames_per_scene=args.frames_per_scene, image_size=args.image_size,
            world_seed=args.world_seed, world_version=args.world_version, seeds=tuple(args.seeds), model_preset=args.model_preset,
            vqvae_steps=args.vqvae_steps, stage1_steps=args.stage1_steps, stage2_steps=args.stage2_steps,
            stage3_steps=args.stage3_steps, stage1_lr=args.stage1_lr, stage2_lr=args.stage2_lr,
            stage3_lr=args.stage3_lr,
            cot_repeats=args.cot_repeats, global_batch_size=args.global_batch_size,
            micro_batch_size=args.micro_batch_size, occ_loss_weight=args.occ_loss_weight,
            eval_max_frames=args.eval_max_frames, eval_max_questions=args.eval_max_questions, workers=args.workers,
            base=args.base, drive_routes=args.drive_routes, drive_route_frames=args.drive_route_frames,
            drive_max_steps=args.drive_max_steps, drive_world_seed=args.drive_world_seed,
        )
        run_ablation(args.out, config, overwrite=args.overwrite)
    except (ValueError, FileExistsError, FileNotFoundError, RuntimeError, OutOfSpaceError) as exc:
        print(f"occvla ablation: error: {exc}", file=sys.stderr)
        return 2
    return 0
