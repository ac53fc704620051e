"""`occvla train`: one stage of training, in one process or under `torchrun`.

  occvla train --config tiny --stage vqvae --data OCC3D_ROOT --out runs/vq
  torchrun --nproc-per-node 2 -m occvla.cli train --config configs/tiny_stage2.yaml --data PREP --out runs/s2
  occvla train ... --resume            # continue from the newest complete checkpoint in --out
  occvla train ... --set optim.lr=3e-4 --set max_steps=500

Exit status: 0 done; 1 refused or failed with a message naming the cause (bad config, corrupt
checkpoint, a frame that cannot be loaded, a non-finite loss).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from occvla.models.stage import Stage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="model preset (tiny, small, paligemma2-3b-224) or a YAML file")
    parser.add_argument("--stage", choices=[s.value for s in Stage], default=None,
                        help="vqvae, 1, 2 or 3 (may be left out when the YAML config names it)")
    parser.add_argument("--data", required=True, type=Path,
                        help="a prepared data directory (train/ and optionally val/ splits); "
                             "for vqvae also an Occ3D root (gts/ + annotations.json)")
    parser.add_argument("--out", required=True, type=Path, help="run directory (checkpoints, logs, resolved config)")
    parser.add_argument("--resume", nargs="?", const="latest", default=None,
                        help="continue the run in --out from its newest complete checkpoint, or from the one given")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field (dotted for nested ones), e.g. optim.lr=3e-4")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (logs still written)")


def run(args: argparse.Namespace) -> int:
    from occvla.models.checkpoint import CheckpointError
    from occvla.train.loop import DataError, NonFiniteLossError
    from occvla.train.run_stage import train_stage
    from occvla.train.stages import resolve_config

    try:
        stage = Stage.parse(args.stage) if args.stage is not None else None
        config = resolve_config(args.config, stage, args.overrides)
        result = train_stage(config, args.data, args.out, resume=args.resume, progress=not args.no_progress,
                             record_data=True)
    except (CheckpointError, DataError, NonFiniteLossError, ValueError, FileNotFoundError) as exc:
        print(f"occvla train: error: {exc}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    last = result.validation
    summary = ", ".join(f"{k}={v:.4g}" for k, v in last.items())
    print(f"occvla train: stage {config.stage.value} reached step {result.final_step}; "
          f"checkpoint {result.last_checkpoint}; validation: {summary or 'none'}")
    return 0

