"""The training measurements of `gpu_check.py` (issue 23, items 3 and 4): a micro synthetic world, the
real `occvla train` loop's throughput on it, and a one-process torchrun FSDP2 stage-2 step.
Imported by gpu_check.py; no CLI of its own.

The world is made (`occvla synth` + `occvla prepare`) in child processes: prepare reads the world
through the nuScenes devkit, which the GPU machine lacks and the check's own process must not import.
On that machine the world is therefore made beforehand on the CPU (`gpu_check.py --make-data DIR`) and
carried; `prepared_split` points a carried split at the world beside it (the index records absolute
roots, which a copy of the tree elsewhere does not have).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch.distributed.fsdp import FSDPModule

from occvla.atomic_write import write_text_atomic
from occvla.data.records import read_index, write_index
from occvla.models.stage import Stage
from occvla.train.loop import train
from occvla.train.stages import build_task, resolve_config

WORLD_DIR, PREPARED_DIR = "world", "prepared"  # --data DIR holds DIR/world and DIR/prepared/train
WORLD_IMAGE_PX = 112


def make_world(root: Path, scenes: int, frames: int, timeout_s: float) -> Path:
    """Synthesise and prepare a micro world under `root` (child processes); returns `root`."""
    world, split = root / WORLD_DIR, root / PREPARED_DIR / "train"
    root.mkdir(parents=True, exist_ok=True)
    cli = [sys.executable, "-m", "occvla.cli"]
    for args in (["synth", "--out", str(world), "--scenes", str(scenes), "--frames-per-scene", str(frames),
                  "--image-size", str(WORLD_IMAGE_PX), "--seed", "0", "--workers", "1", "--val-fraction", "0",
                  "--no-progress"],
                 ["prepare", "--synthetic", str(world), "--split", "train", "--out", str(split)]):
        proc = subprocess.run(cli + args, capture_output=True, text=True, timeout=timeout_s)
        if proc.returncode != 0:
            raise RuntimeError(f"occvla {args[0]} failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
    return root


def prepared_split(data: Path, scratch: Path) -> Path:
    """The prepared train split of `data`; when its recorded roots are gone (the tree was copied to
    another path), a copy under `scratch` whose index points at `data/world` instead."""
    split = data / PREPARED_DIR / "train"
    index = read_index(split)
    if Path(index.nuscenes_dataroot).is_dir() and Path(index.occ3d_root).is_dir():
        return split
    world = (data / WORLD_DIR).resolve()
    moved = scratch / "train"
    shutil.copytree(split, moved)
    write_index(moved, dataclasses.replace(index, nuscenes_dataroot=str(world / "nuscenes"),
                                           occ3d_root=str(world / "occ3d")))
    return moved


def _config(preset: str, stage: Stage, steps: int, batch: int, micro: int, workers: int, extra: tuple[str, ...] = ()):
    overrides = [f"max_steps={steps}", f"global_batch_size={batch}", f"micro_batch_size={micro}",
                 f"num_workers={workers}", "val_batches=0", f"checkpoint_every={steps + 1}",
                 "optim.warmup_steps=1", "text_tasks=[cot]", *extra]
    return resolve_config(preset, stage, overrides)


def _timed_run(config, split: Path, kept: list | None = None):
    def build(cfg, info):
        task = build_task(cfg, info, data=split)
        if kept is not None:
            kept.append(task.model)
        return task

    with tempfile.TemporaryDirectory() as run_dir:
        start = time.perf_counter()
        result = train(config, build, Path(run_dir), progress=False, time_phases=True)
        return result, time.perf_counter() - start


def train_throughput(split: Path, presets: tuple[str, ...], stages: tuple[str, ...], steps: int, skip: int,
                     batch: int, micro: int, workers: int, log) -> dict:
    """samples/s of the real loop (loader included) per preset and stage; the first `skip` steps
    (model on the device, DataLoader start-up, cuBLAS warm-up) are left out."""
    cases = []
    on_cuda = torch.cuda.is_available()
    for preset in presets:
        for name in stages:
            stage = Stage.parse(name)
            if on_cuda:
                torch.cuda.reset_peak_memory_stats()
            result, wall = _timed_run(_config(preset, stage, steps, batch, micro, workers), split)
            t = result.times
            phases = {k: getattr(t, k)[skip:] for k in ("data_wait", "forward", "backward", "optimizer")}
            step_s = [sum(v) for v in zip(*phases.values(), strict=True)]
            case = {
                "preset": preset, "stage": stage.value, "timed_steps": len(step_s),
                "samples_per_s": sum(t.samples[skip:]) / sum(step_s),
                "step_s_median": statistics.median(step_s),
                "data_wait_fraction": sum(phases["data_wait"]) / sum(step_s),
                "peak_allocated_gib": torch.cuda.max_memory_allocated() / 2**30 if on_cuda else None,
                "wall_s": wall, "global_batch": batch, "micro_batch": micro, "workers": workers,
            }
            cases.append(case)
            log(f"  {preset} stage {stage.value}: {case['samples_per_s']:.2f} samples/s, "
                f"{case['step_s_median']:.3f} s/step, data wait {100 * case['data_wait_fraction']:.1f} %")
    return {"cases": cases}


def torchrun_fsdp2(script: Path, split: Path, preset: str, steps: int, timeout_s: float) -> dict:
    """Launch `script --fsdp-worker` under torchrun with one process; returns the worker's report."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "fsdp2.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", str(script),
               "--fsdp-worker", str(report), "--data", str(split), "--fsdp-preset", preset,
               "--fsdp-steps", str(steps)]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        wall = time.perf_counter() - start
        if proc.returncode != 0 or not report.is_file():
            text = proc.stdout + proc.stderr
            first = text.find("Traceback")  # the worker's own error, not torchrun's summary after it
            raise RuntimeError(f"torchrun exited {proc.returncode}: {text[first:first + 3000] if first >= 0 else text[-3000:]}")
        return {**json.loads(report.read_text()), "wall_s": wall}


def fsdp_worker(report: Path, split: Path, preset: str, steps: int) -> int:
    """One torchrun rank: join a world-size-1 process group (NCCL on CUDA, gloo on the CPU) and train
    `steps` stage-2 steps through the loop's FSDP2 path. `init_distributed` joins a group only above
    one process, so the group is made here; the loop then shards as it would on many GPUs."""
    on_cuda = torch.cuda.is_available()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if on_cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group("nccl" if on_cuda else "gloo",
                            device_id=torch.device("cuda", local_rank) if on_cuda else None)
    backend, world = dist.get_backend(), dist.get_world_size()
    kept: list = []
    config = _config(preset, Stage.JOINT_OCC_LANGUAGE, steps, 1, 1, 0, extra=("parallel.strategy=fsdp2",))
    result, wall = _timed_run(config, split, kept)
    t = result.times
    step_s = [sum(v) for v in zip(t.data_wait, t.forward, t.backward, t.optimizer, strict=True)]
    sharded = [name for name, m in kept[0].named_modules() if isinstance(m, FSDPModule)]
    write_text_atomic(report, json.dumps({
        "backend": backend, "world_size": world, "preset": preset, "steps": result.final_step,
        "step_s": step_s, "losses": {str(k): v for k, v in result.train_losses.items()},
        "fsdp_modules": len(sharded), "device": "cuda" if on_cuda else "cpu", "train_wall_s": wall,
        "nuscenes_imported": "nuscenes" in sys.modules,
    }))
    return 0
