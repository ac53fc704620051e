"""Launching real training runs from the tests: in this process, as a subprocess, or under torchrun.

CPU kernels reduce in an order that depends on the thread count, so every run a test compares is
made with one intra-op thread (torchrun's default for its workers); then one process and two
processes agree bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from occvla.models.checkpoint import CHECKPOINTS_DIR, MODEL_FILE, list_checkpoints
from occvla.train.metrics_log import read_metrics

# The VQ-VAE stage on the tiny preset, as small as a real run gets: global batch 2, 1 per forward.
VQVAE_QUICK = ["global_batch_size=2", "micro_batch_size=1", "val_batches=1", "optim.warmup_steps=2"]


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["OMP_NUM_THREADS"] = "1"
    env.pop("RANK", None)
    env.pop("WORLD_SIZE", None)
    return env


def cli_args(config: str, stage: str, data: Path, out: Path, overrides: list[str]) -> list[str]:
    args = ["train", "--config", config, "--stage", stage, "--data", str(data), "--out", str(out), "--no-progress"]
    for item in overrides:
        args += ["--set", item]
    return args


def run_cli(args: list[str], nproc: int = 1, check: bool = True, timeout: float = 240) -> subprocess.CompletedProcess:
    if nproc == 1:
        cmd = [sys.executable, "-m", "occvla.cli", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
               "-m", "occvla.cli", *args]
    proc = subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr[-4000:]}")
    return proc


@contextlib.contextmanager
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


INSTRUMENTED_TRAIN = Path(__file__).with_name("instrumented_train.py")
FORK_LAUNCHER = Path(__file__).with_name("fork_launcher.py")


def run_instrumented(cli: list[str], instruments: list[str], nproc: int = 1, timeout: float = 240) -> subprocess.CompletedProcess:
    """`occvla train` through instrumented_train.py (its docstring lists the instruments), as one
    process or under torchrun; returns the finished process, whatever its exit status."""
    script = [str(INSTRUMENTED_TRAIN), *instruments, "--", *cli]
    if nproc == 1:
        cmd = [sys.executable, *script]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}", *script]
    return subprocess.run(cmd, env=subprocess_env(), capture_output=True, text=True, timeout=timeout)


def gradient_recorder(grad_norm_fn, out_dir: Path, rank: int = 0):
    """Wraps the loop's `_grad_norm(params, max_norm)` (called once per optimizer step, after the
    gradient all-reduce and before clipping): rank 0 first writes every parameter's gradient, keyed by
    its position in the list, to out_dir/step_NNNN.safetensors."""
    out_dir = Path(out_dir)
    steps = [0]

    def recording(params, max_norm):
        steps[0] += 1
        if rank == 0:
            out_dir.mkdir(parents=True, exist_ok=True)
            grads = {f"{i:05d}": p.grad.detach().clone().contiguous() for i, p in enumerate(params) if p.grad is not None}
            save_file(grads, str(out_dir / f"step_{steps[0]:04d}.safetensors"))
        return grad_norm_fn(params, max_norm)

    return recording


def recorded_gradients(out_dir: Path) -> dict[int, dict[str, torch.Tensor]]:
    return {int(p.stem.removeprefix("step_")): load_file(str(p)) for p in sorted(Path(out_dir).glob("step_*.safetensors"))}


def final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    step, path = list_checkpoints(Path(run_dir) / CHECKPOINTS_DIR)[-1]
    return load_file(str(path / MODEL_FILE))


def train_losses(run_dir: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in read_metrics(run_dir, "train")}


def max_abs_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def read_json(path: Path):
    return json.loads(Path(path).read_text())
