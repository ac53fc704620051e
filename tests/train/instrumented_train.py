"""`occvla train` with test instruments, run as a script or under torchrun:

  [torchrun ...] instrumented_train.py [--kill-at-manifest STEP SNAPSHOT] [--log-resume FILE] [--grads DIR] -- ARGS

ARGS are the `occvla` command line. The instruments (also imported by fork_launcher.py):
--kill-at-manifest: the process SIGKILLs itself while writing step STEP's checkpoint manifest, as if its
  node died (no cleanup, no flush). Just before, it copies what the run had reached into SNAPSHOT:
  metrics.jsonl (every step up to STEP logged) and step STEP's model.safetensors (complete: the
  manifest is the last file of a checkpoint).
--log-resume: rank 0 appends the step of every checkpoint the run resumes from to FILE, one per line.
--grads: every optimizer step's gradients, all-reduced and before clipping, written by rank 0 as
  DIR/step_NNNN.safetensors (see `runs.gradient_recorder`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
from pathlib import Path

from runs import gradient_recorder

import occvla.train.checkpoint as ckpt
import occvla.train.loop as loop
from occvla.cli import main
from occvla.models.checkpoint import MANIFEST_FILE, MODEL_FILE
from occvla.train.metrics_log import METRICS_FILE


def _rank() -> int:
    return int(os.environ.get("RANK", "0"))


def kill_at_manifest(step: int, snapshot: Path) -> None:
    real_write = ckpt._fsync_write_text

    def write_then_die(path: Path, text: str) -> None:
        if path.name == MANIFEST_FILE and json.loads(text)["step"] == step:
            tmp = path.parent  # <run>/checkpoints/.tmp-step_N
            snapshot.mkdir(parents=True)
            shutil.copy(tmp.parent.parent / METRICS_FILE, snapshot)
            shutil.copy(tmp / MODEL_FILE, snapshot)
            os.kill(os.getpid(), signal.SIGKILL)
        real_write(path, text)

    ckpt._fsync_write_text = write_then_die


def log_resume(file: Path) -> None:
    real_load = ckpt.load_training_state

    def load_and_log(path, model, optimizer):
        state = real_load(path, model, optimizer)
        if _rank() == 0:
            with Path(file).open("a") as f:
                f.write(f"{state.step}\n")
        return state

    ckpt.load_training_state = load_and_log


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--kill-at-manifest", nargs=2, metavar=("STEP", "SNAPSHOT"))
    parser.add_argument("--log-resume", type=Path)
    parser.add_argument("--grads", type=Path)
    parser.add_argument("cli", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    if args.kill_at_manifest:
        kill_at_manifest(int(args.kill_at_manifest[0]), Path(args.kill_at_manifest[1]))
    if args.log_resume is not None:
        log_resume(args.log_resume)
    if args.grads is not None:
        loop._grad_norm = gradient_recorder(loop._grad_norm, args.grads, rank=_rank())
    sys.exit(main(args.cli[1:] if args.cli[:1] == ["--"] else args.cli))
