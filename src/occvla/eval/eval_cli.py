"""`occvla eval --split PREP --checkpoint RUN_OR_CKPT --out DIR`: the paper's metrics on a prepared split.

    occvla eval --split prep/val --checkpoint runs/stage3 --out runs/eval
    occvla eval ... --max-frames 20 --no-occupancy --batch-size 4
    occvla eval ... --collision uniad   # the field's raster check, comparable with UniAD's tables
    occvla eval ... --rerun eval.rrd    # and a Rerun recording of every evaluated frame (eval_recording)

Writes DIR/metrics.json, DIR/predictions.jsonl, DIR/report.md and DIR/pictures/ (see
occvla.eval.evaluate). Exit status: 0 done; 2 refused with a message naming the cause.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from occvla.eval.evaluate import EvalConfig
from occvla.metrics import CollisionConvention


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = EvalConfig()
    parser.add_argument("--split", required=True, type=Path, help="a prepared split directory (e.g. the val split)")
    parser.add_argument("--checkpoint", required=True, type=Path,
                        help="a training run directory (its newest checkpoint) or a checkpoint step directory")
    parser.add_argument("--out", required=True, type=Path, help="output folder (created; see --overwrite)")
    parser.add_argument("--tokenizer", type=Path, help="tokenizer directory (default: the run's, else the split's)")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--max-frames", type=int, default=defaults.max_frames, help="0: every frame")
    parser.add_argument("--max-questions", type=int, default=defaults.max_questions, help="0: every question")
    parser.add_argument("--pictures", type=int, default=defaults.num_pictures, help="frames pictured in the report")
    parser.add_argument("--no-occupancy", action="store_true", help="do not decode occupancy (no mIoU)")
    parser.add_argument("--collision", choices=[c.value for c in CollisionConvention],
                        default=defaults.collision_convention.value,
                        help="collision check: exact boxes (this project's), or the 0.5 m BEV raster from the "
                             "lidar as UniAD (future vehicles) or VAD (current vehicles and pedestrians) draw it")
    parser.add_argument("--collision-exclude", nargs="*", default=list(defaults.collision_exclude),
                        help="--collision exact only: detection names left out of the collision check")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                        help="after the evaluation, a Rerun recording of every evaluated frame, one time line per "
                             "scene (needs the rerun extra)")


def run(args: argparse.Namespace) -> int:
    from occvla.data.errors import DataFormatError
    from occvla.eval.evaluate import evaluate
    from occvla.eval.trained_model import load_trained_model
    from occvla.models.checkpoint import CheckpointError

    try:
        if args.rerun is not None:  # refused before the evaluation runs, not after
            from occvla.viz.rerun_recording import check_rrd_path, import_rerun

            check_rrd_path(args.rerun)
            import_rerun()
        config = EvalConfig(
            batch_size=args.batch_size, max_frames=args.max_frames, max_questions=args.max_questions,
            with_occupancy=not args.no_occupancy, num_pictures=args.pictures,
            collision_convention=CollisionConvention(args.collision), collision_exclude=tuple(args.collision_exclude),
            progress=not args.no_progress,
        )
        trained = load_trained_model(args.checkpoint, split_dir=args.split, tokenizer_dir=args.tokenizer,
                                     device=args.device)
        results = evaluate(trained, args.split, args.out, config, overwrite=args.overwrite)
        if args.rerun is not None:
            from occvla.eval.eval_recording import write_eval_recording

            write_eval_recording(args.split, args.out, args.rerun)
    except (DataFormatError, CheckpointError, ValueError, FileExistsError, FileNotFoundError) as exc:
        print(f"occvla eval: error: {exc}", file=sys.stderr)
        return 2
    scalars = results.scalars()
    shown = [k for k in ("l2_mean_upto_avg_m", "l2_at_avg_m", "meta_overall_acc_pct", "occ_miou_pct", "qa_acc_pct")
             if k in scalars]
    print("occvla eval: " + ", ".join(f"{k}={scalars[k]:.3g}" for k in shown))
    print(f"wrote {args.out / 'report.md'} and {args.out / 'metrics.json'}")
    if args.rerun is not None:
        print(f"wrote {args.rerun}")
    return 0
