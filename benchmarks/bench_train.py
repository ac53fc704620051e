"""Training-loop benchmark (CPU or CUDA): for each model preset and stage, the real `occvla train`
loop on a prepared synthetic split, and per step:

  samples/s, seconds per step split into data wait / forward / backward / optimizer (the optimizer
  phase includes the loss reduction across micro-batches, clipping and zero_grad), the data-wait
  fraction (target < 5 %), and the process's peak memory (CPU: resident-set high-water mark VmHWM
  of the training process; CUDA: torch.cuda.max_memory_allocated).

Each (preset, stage, workers) case runs in a fresh process so peak memory is its own. The first
`--skip` steps (lazy initialisation, DataLoader start-up) are left out of the averages.

Usage:
  .venv/bin/python benchmarks/bench_train.py [--presets tiny small] [--stages 2] [--workers 0 2]
      [--steps 8] [--skip 2] [--data PREPARED_DIR] [--threads N]
Without --data, a micro world is synthesised and prepared into a temporary directory (~15 s).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DATA_WAIT_TARGET = 0.05
# Micro world: 3 scenes x 16 key frames -> 6 prepared frames per scene after the history/future window.
WORLD_SCENES, WORLD_FRAMES, WORLD_IMAGE_PX = 3, 16, 112


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def _make_data(root: Path) -> Path:
    from occvla.cli import main

    world, prepared = root / "world", root / "prepared"
    assert main(["synth", "--out", str(world), "--scenes", str(WORLD_SCENES), "--frames", str(WORLD_FRAMES),
                 "--image-size", str(WORLD_IMAGE_PX), "--seed", "0", "--workers", "1"]) == 0
    assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(prepared / "train")]) == 0
    return prepared


def _one_case(args: argparse.Namespace) -> None:
    """Child process: train `--steps` steps of one case and print one JSON line of timings."""
    import torch

    from occvla.models.stage import Stage
    from occvla.train.loop import train
    from occvla.train.stages import build_task, resolve_config

    if args.threads:
        torch.set_num_threads(args.threads)
    stage = Stage.parse(args.case_stage)
    data = Path(args.data) if stage is not Stage.VQVAE else Path(args.data).parent / "world" / "occ3d"
    overrides = [f"max_steps={args.steps}", f"global_batch_size={args.batch}", f"micro_batch_size={args.micro}",
                 f"num_workers={args.case_workers}", "val_batches=0", f"checkpoint_every={args.steps + 1}",
                 "optim.warmup_steps=1"]
    if stage is not Stage.VQVAE:
        overrides.append("text_tasks=[cot]")
    config = resolve_config(args.case_preset, stage, overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        wall = time.perf_counter()
        result = train(config, functools.partial(build_task, data=data), Path(run_dir), progress=False,
                       time_phases=True)
        wall = time.perf_counter() - wall
    t = result.times
    keep = slice(args.skip, None)
    phases = {name: getattr(t, name)[keep] for name in ("data_wait", "forward", "backward", "optimizer")}
    steps = len(phases["forward"])
    step_s = [sum(v) for v in zip(*phases.values(), strict=True)]
    peak = (torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else _status_kb("VmHWM") / 1024)
    print(json.dumps({
        "preset": args.case_preset, "stage": stage.value, "workers": args.case_workers, "steps": steps,
        "samples_per_s": sum(t.samples[keep]) / sum(step_s),
        "s_per_step": {k: sum(v) / steps for k, v in phases.items()},
        "step_s": sum(step_s) / steps,
        "data_wait_fraction": sum(phases["data_wait"]) / sum(step_s),
        "peak_mib": peak, "peak_kind": "cuda_max_allocated" if torch.cuda.is_available() else "process_VmHWM",
        "wall_s": wall,
    }))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--stages", nargs="+", default=["2"])
    parser.add_argument("--workers", nargs="+", type=int, default=[0, 2])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--skip", type=int, default=2)
    parser.add_argument("--batch", type=int, default=2, help="global batch size")
    parser.add_argument("--micro", type=int, default=2, help="micro-batch size")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--data", type=Path, help="a prepared data directory (holding train/)")
    parser.add_argument("--case-preset", help=argparse.SUPPRESS)
    parser.add_argument("--case-stage", help=argparse.SUPPRESS)
    parser.add_argument("--case-workers", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case_preset:
        _one_case(args)
        return 0
    if args.steps <= args.skip:
        parser.error("--steps must exceed --skip")
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or _make_data(Path(tmp))
        print(f"bench_train: data {data}; {args.steps} steps per case, first {args.skip} skipped; global batch "
              f"{args.batch}, micro-batch {args.micro}; threads {args.threads or 'default'}; cpu count {os.cpu_count()}")
        for preset in args.presets:
            for stage in args.stages:
                for workers in args.workers:
                    cmd = [sys.executable, __file__, "--case-preset", preset, "--case-stage", stage,
                           "--case-workers", str(workers), "--data", str(data), "--steps", str(args.steps),
                           "--skip", str(args.skip), "--batch", str(args.batch), "--micro", str(args.micro),
                           "--threads", str(args.threads)]
                    proc = subprocess.run(cmd, capture_output=True, text=True)
                    if proc.returncode != 0:
                        print(f"{preset} stage {stage} workers {workers}: FAILED\n{proc.stderr[-3000:]}")
                        continue
                    r = json.loads(proc.stdout.strip().splitlines()[-1])
                    s = r["s_per_step"]
                    verdict = "ok" if r["data_wait_fraction"] < DATA_WAIT_TARGET else "ABOVE TARGET"
                    print(f"{preset:>6} stage {stage} workers {workers}: {r['samples_per_s']:.2f} samples/s, "
                          f"{r['step_s']:.3f} s/step = data {s['data_wait']:.3f} + fwd {s['forward']:.3f} + "
                          f"bwd {s['backward']:.3f} + opt {s['optimizer']:.3f}; data-wait "
                          f"{100 * r['data_wait_fraction']:.1f} % ({verdict}, target < {100 * DATA_WAIT_TARGET:.0f} %); "
                          f"peak {r['peak_mib']:.0f} MiB ({r['peak_kind']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
