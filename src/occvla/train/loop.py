"""The training loop shared by every stage: one process or torchrun, DDP or FSDP2, exact resume.

Per optimizer step: set the scheduled learning rates, run `A` micro-batches (gradients
synchronised only on the last, under DDP / FSDP2), average the loss terms over micro-batches and
processes (one host sync), stop on a non-finite loss before the update, clip, step. Checkpoints hold
everything a bit-exact continuation needs: weights, optimizer, schedule, every rank's RNG and the
data position (= the step, see `sampler.py`).
"""

from __future__ import annotations

import contextlib
import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.distributed.fsdp import FSDPModule
from torch.distributed.tensor import DTensor
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from occvla.atomic_write import write_text_atomic
from occvla.models.checkpoint import CHECKPOINTS_DIR, TrainerState
from occvla.models.config_io import config_to_json
from occvla.models.policy import training_policy_files
from occvla.train import checkpoint as ckpt
from occvla.train.config import ParallelStrategy, TrainConfig, config_to_dict
from occvla.train.data_source import check_resume_data, record_data
from occvla.train.distributed import (
    DistInfo,
    all_reduce_mean,
    apply_activation_checkpoint,
    gathered_for_inference,
    init_distributed,
    teardown_distributed,
    wrap_for_training,
)
from occvla.train.metrics_log import MetricsLogger
from occvla.train.resume import (
    check_resume_compatible,
    check_same_architecture,
    find_resume_point,
    sole_writer,
)
from occvla.train.sampler import GlobalBatchSampler
from occvla.train.schedule import PEAK_LR_KEY, WarmupCosineSchedule
from occvla.train.task import LossModule, StageTask
from occvla.train.validation import run_validation

RESOLVED_CONFIG_FILE = "config.json"
# Per-rank RNG streams are offset so that processes draw different random numbers.
_RANK_SEED_STRIDE = 7919
_FRAMES_NAMED = 16  # sample tokens quoted in a non-finite-loss error (a global batch may hold thousands)


class NonFiniteLossError(RuntimeError):
    pass


class DataError(RuntimeError):
    """A training sample could not be loaded; the message names the frame."""


@dataclass
class StepTimes:
    """Seconds per phase of every step of this run (the benchmark reads these; with
    `time_phases=True` CUDA work is synchronised at each phase boundary so the split is honest)."""

    data_wait: list[float] = field(default_factory=list)
    forward: list[float] = field(default_factory=list)
    backward: list[float] = field(default_factory=list)
    optimizer: list[float] = field(default_factory=list)  # + loss reduction, clipping, zero_grad
    samples: list[int] = field(default_factory=list)  # global samples of each step


@dataclass
class TrainResult:
    run_dir: Path
    final_step: int
    last_checkpoint: Path | None
    train_losses: dict[int, float] = field(default_factory=dict)
    validation: dict[str, float] = field(default_factory=dict)
    times: StepTimes = field(default_factory=StepTimes)


class _FrameNamingDataset(Dataset):
    """Re-raises a sample's load error as a DataError naming the frame."""

    def __init__(self, inner: Dataset, describe: Callable[[int], str]):
        self.inner = inner
        self.describe = describe

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]

    def __getitem__(self, index: int):
        try:
            return self.inner[index]
        except Exception as exc:
            raise DataError(f"cannot load training frame {self.describe(index)}: {exc}") from exc


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _autocast(config: TrainConfig, device: torch.device) -> torch.autocast | None:
    if device.type == "cuda" and config.parallel.bf16_autocast:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return None  # CPU: fp32, so the exactness tests compare like with like


def _build_optimizer(task: StageTask, config: TrainConfig) -> tuple[torch.optim.Optimizer, list[nn.Parameter]]:
    groups, clipped = [], []
    for group in task.param_groups(task.model):
        params = [p for p in group.params if p.requires_grad]
        if not params:
            continue
        scale = config.optim.lr_scale_for(group.name, group.lr_scale)
        peak = config.optim.lr * scale
        groups.append({
            "params": params,
            "name": group.name,
            PEAK_LR_KEY: peak,
            "lr": peak,
            "weight_decay": config.optim.weight_decay if group.weight_decay else 0.0,
        })
        if scale > 0:  # an lr-0 group (VQ-VAE decoder in stage 2) must not shrink others' steps
            clipped.extend(params)
    if not groups:
        raise ValueError(f"stage {task.name}: no trainable parameters")
    optimizer = torch.optim.AdamW(groups, lr=config.optim.lr, betas=config.optim.betas, eps=config.optim.eps)
    return optimizer, clipped


def _grad_norm(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    with_grad = [p for p in params if p.grad is not None]
    if not with_grad:
        return torch.zeros(())
    norm = torch.nn.utils.clip_grad_norm_(with_grad, max_norm if max_norm > 0 else math.inf)
    return norm.full_tensor() if isinstance(norm, DTensor) else norm


@contextlib.contextmanager
def _grad_sync(module: nn.Module, enabled: bool):
    """Skip the gradient all-reduce / reduce-scatter on all but the last micro-batch."""
    if isinstance(module, DistributedDataParallel) and not enabled:
        with module.no_sync():
            yield
    elif isinstance(module, FSDPModule):
        module.set_requires_gradient_sync(enabled)
        yield
    else:
        yield


def _named(frames: list[str]) -> str:
    shown = ", ".join(frames[:_FRAMES_NAMED])
    return shown if len(frames) <= _FRAMES_NAMED else f"{shown}, ... ({len(frames)} in all)"


def train(
    config: TrainConfig,
    build_task: Callable[[TrainConfig, DistInfo], StageTask],
    run_dir: Path,
    resume: str | None = None,
    on_step_end: Callable[[int, dict[str, float]], None] | None = None,
    progress: bool = True,
    time_phases: bool = False,
    data: Path | None = None,
) -> TrainResult:
    """Train `config.stage` to `config.max_steps`. `resume`: None, "latest" or a checkpoint path.
    `data` (the CLI's --data) is recorded in the run, and a resume on other data refused (data_source.py)."""
    info = init_distributed()
    failed = True
    try:
        with sole_writer(Path(run_dir), info):
            result = _train(config, build_task, Path(run_dir), resume, info, on_step_end, progress, time_phases, data)
        failed = False
        return result
    finally:
        if failed:
            # Another rank may be blocked in a collective; torchrun tears the group down.
            if torch.distributed.is_initialized():
                torch.distributed.destroy_process_group()
        else:
            teardown_distributed()


def _train(config, build_task, run_dir, resume, info, on_step_end, progress, time_phases, data) -> TrainResult:
    resume_from = find_resume_point(run_dir, resume)
    if resume_from is not None and data is not None:
        check_resume_data(run_dir, data)
    _seed_everything(config.seed)  # identical initial weights on every rank
    task = build_task(config, info)
    model = task.model.to(info.device)
    on_cuda = info.device.type == "cuda"
    if on_cuda and config.parallel.activation_checkpointing:
        apply_activation_checkpoint(model, task.checkpoint_unit_types)
    units = task.shard_units(model)
    loss_module = LossModule(model, task.loss_fn)
    train_module = wrap_for_training(
        loss_module,
        config.parallel.strategy,
        info,
        units if config.parallel.strategy is ParallelStrategy.FSDP2 else [],
        bf16_params=on_cuda and config.parallel.bf16_autocast,
        find_unused_parameters=config.parallel.find_unused_parameters,
    )
    optimizer, clipped = _build_optimizer(task, config)
    schedule = WarmupCosineSchedule(config.optim.warmup_steps, config.max_steps, config.optim.min_lr_ratio)
    accum = config.accumulation_steps(info.world_size)
    start_step = 0
    if resume_from is not None:
        check_same_architecture(resume_from, task.model_config)
        state = ckpt.load_training_state(resume_from, model, optimizer)
        check_resume_compatible(state.config, config, resume_from)
        start_step = state.step
        if state.world_size != info.world_size:
            _seed_everything(config.seed + _RANK_SEED_STRIDE * (info.rank + 1) + start_step)
    else:
        _seed_everything(config.seed + _RANK_SEED_STRIDE * info.rank)
    run_dir.mkdir(parents=True, exist_ok=True)
    if info.is_main and data is not None:
        record_data(run_dir, data)
    if info.is_main:
        write_text_atomic(run_dir / RESOLVED_CONFIG_FILE, json.dumps(config_to_dict(config), indent=1),
                          tmp=run_dir / (RESOLVED_CONFIG_FILE + ".tmp"))
        if task.save_run_files is not None:
            task.save_run_files(run_dir)
    if task.prepare is not None:
        with gathered_for_inference(train_module):
            task.prepare(model, info.device, run_dir)

    sampler = GlobalBatchSampler(
        len(task.train_dataset), config.global_batch_size, config.micro_batch_size,
        info.rank, info.world_size, config.seed, start_step, config.max_steps,
    )
    loader = DataLoader(
        _FrameNamingDataset(task.train_dataset, task.describe_item),
        batch_sampler=sampler,
        collate_fn=task.collate,
        num_workers=config.num_workers,
        pin_memory=on_cuda,
        persistent_workers=False,
        # Its own generator: worker seeds then never consume the global RNG that resume restores.
        generator=torch.Generator().manual_seed(config.seed + start_step),
    )
    autocast = _autocast(config, info.device)
    logger = MetricsLogger(run_dir, enabled=info.is_main, start_step=start_step)
    bar = tqdm(total=config.max_steps, initial=start_step, disable=not (progress and info.is_main),
               desc=f"stage {task.name}", dynamic_ncols=True)
    # What a report needs (stage, lambda, occupancy in its history, lineage), fixed before the first save.
    policy_files = training_policy_files(config.stage.value, task.model_config, config.init_from)
    result = TrainResult(run_dir=run_dir, final_step=start_step, last_checkpoint=resume_from)
    times = result.times
    sync = torch.cuda.synchronize if (on_cuda and time_phases) else (lambda: None)
    batches = iter(loader)
    train_module.train()
    try:
        for step in range(start_step, config.max_steps):
            t_step = time.perf_counter()
            lr_factor = schedule.apply(optimizer, step)
            sums: torch.Tensor | None = None
            names: list[str] = []
            step_samples = 0
            step_frames: list[str] = []  # this process's frames of the step, named if the loss is not finite
            phase = [0.0, 0.0, 0.0]  # data wait, forward, backward
            for micro in range(accum):
                t0 = time.perf_counter()
                batch = next(batches).to(info.device, non_blocking=True)
                if task.transform_batch is not None:
                    batch = task.transform_batch(batch)
                step_samples += task.samples_in(batch)
                step_frames += batch.sample_tokens
                sync()
                t1 = time.perf_counter()
                with _grad_sync(train_module, micro == accum - 1):
                    with autocast if autocast is not None else contextlib.nullcontext():
                        out = train_module(batch)
                    sync()
                    t2 = time.perf_counter()
                    (out.total / accum).backward()
                    sync()
                t3 = time.perf_counter()
                phase[0] += t1 - t0
                phase[1] += t2 - t1
                phase[2] += t3 - t2
                names = ["loss", *sorted(out.terms)]
                values = torch.stack([out.total.detach().float()] + [out.terms[k].detach().float() for k in names[1:]])
                sums = values if sums is None else sums + values
            t4 = time.perf_counter()
            assert sums is not None
            means = all_reduce_mean(sums / accum).cpu().tolist()  # the step's one host sync
            scalars = dict(zip(names, means, strict=True))
            if not all(math.isfinite(v) for v in means):
                terms = ", ".join(f"{k}={v}" for k, v in scalars.items())
                kept = result.last_checkpoint or "none (no checkpoint was written yet)"
                raise NonFiniteLossError(
                    f"stage {task.name}: non-finite loss at step {step + 1} ({terms}); the update was not applied; "
                    f"last good checkpoint: {kept}; the step's frames (process {info.rank}): {_named(step_frames)}"
                )
            grad_norm = float(_grad_norm(clipped, config.optim.grad_clip_norm))
            if not math.isfinite(grad_norm):
                raise NonFiniteLossError(
                    f"stage {task.name}: non-finite gradient norm at step {step + 1} (losses finite: {scalars}); "
                    f"the update was not applied; last good checkpoint: {result.last_checkpoint}"
                )
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            sync()
            t5 = time.perf_counter()
            global_samples = step_samples * info.world_size
            times.data_wait.append(phase[0])
            times.forward.append(phase[1])
            times.backward.append(phase[2])
            times.optimizer.append(t5 - t4)
            times.samples.append(global_samples)
            done = step + 1
            result.final_step = done
            result.train_losses[done] = scalars["loss"]
            scalars.update(grad_norm=grad_norm, lr=config.optim.lr * lr_factor,
                           samples_per_s=global_samples / max(t5 - t_step, 1e-9))
            if done % config.log_every == 0 or done == config.max_steps:
                logger.log("train", done, scalars)
            bar.update(1)
            bar.set_postfix(loss=f"{scalars['loss']:.4f}", samples_s=f"{scalars['samples_per_s']:.1f}")
            if (config.val_every and done % config.val_every == 0) or done == config.max_steps:
                val = run_validation(task, train_module, info, config.micro_batch_size, config.val_batches, autocast)
                if val:
                    logger.log("val", done, val)
                    result.validation = val
            if done % config.checkpoint_every == 0 or done == config.max_steps:
                state = TrainerState(
                    step=done,
                    samples_seen=done * config.global_batch_size,
                    world_size=info.world_size,
                    schedule=schedule.state_dict(done),
                    config=config_to_dict(config),
                )
                result.last_checkpoint = ckpt.save_checkpoint(
                    run_dir / CHECKPOINTS_DIR, model, optimizer, state, config.keep_last,
                    model_config_json=config_to_json(task.model_config), extra_files=policy_files,
                )
            if on_step_end is not None:
                on_step_end(done, scalars)
    finally:
        bar.close()
        logger.close()
    return result
