"""Rules of the training loop (occvla.train.loop) that no stage's numbers show, run through the real
`train()` on a toy task: two 2-element parameters, constant inputs, one sample per step, one process.

- a parameter that gets no gradient in a step is not moved by that step;
- an lr-0 parameter group (stage 2's VQ-VAE decoder) does not count in the gradient clip;
- a non-finite gradient names the step it happened in;
- a resume on another process count reseeds every stream by its documented rule;
- a non-finite loss names (at most 16 of) the step's frames;
- under FSDP2 every shard unit the task names is sharded apart (a 2-process gloo run).
"""

from __future__ import annotations

import json
import math
import random
import socket
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_FILE,
    TRAINER_FILE,
    list_checkpoints,
    manifest_text,
)
from occvla.models.outputs import LossOutput
from occvla.models.stage import Stage
from occvla.models.vqvae_config import VQVAEConfig
from occvla.train.config import OptimConfig, TrainConfig
from occvla.train.loop import NonFiniteLossError, train
from occvla.train.task import ParamGroup, StageTask

from .runs import subprocess_env


@dataclass
class _Batch:
    x: torch.Tensor
    sample_tokens: list[str]

    def to(self, device, non_blocking: bool = False) -> _Batch:
        return _Batch(self.x.to(device, non_blocking=non_blocking), self.sample_tokens)

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]


class _Frames(Dataset):
    """Frames whose input is all ones: every gradient below is known in closed form."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int):
        return torch.ones(2), f"frame{index}"


def _collate(items) -> _Batch:
    return _Batch(torch.stack([x for x, _ in items]), [token for _, token in items])


class _TwoParts(nn.Module):
    def __init__(self):
        super().__init__()
        self.main = nn.Parameter(torch.ones(2))
        self.side = nn.Parameter(torch.ones(2))


def _config(max_steps: int, **optim) -> TrainConfig:
    # constant lr (no warm-up, min_lr_ratio 1): each step's update is AdamW's with lr 0.1
    optim = {"lr": 0.1, "warmup_steps": 0, "min_lr_ratio": 1.0, **optim}
    return TrainConfig(stage=Stage.VQVAE, global_batch_size=1, micro_batch_size=1, max_steps=max_steps,
                       val_batches=0, checkpoint_every=1, keep_last=5, optim=OptimConfig(**optim))


def _builder(loss_fn, side_lr_scale: float = 1.0, prepare=None):
    """build_task for train(): the toy model, its two parameter groups ("main", "side") and `loss_fn`
    (model, batch, call number from 1) -> total loss."""
    calls = [0]

    def loss(model, batch):
        calls[0] += 1
        return LossOutput(total=loss_fn(model, batch, calls[0]))

    def build(config, info):
        model = _TwoParts()
        return StageTask(
            name="toy", model=model, model_config=VQVAEConfig.tiny(), loss_fn=loss,
            train_dataset=_Frames(), val_dataset=None, collate=_collate,
            param_groups=lambda m: [ParamGroup("main", [m.main]), ParamGroup("side", [m.side], side_lr_scale)],
            prepare=prepare,
        )

    return build


def _after_each_step(build):
    """(build_task that keeps the model, on_step_end that records both parameters after each step)."""
    models, seen = [], {}

    def keeping(config, info):
        task = build(config, info)
        models.append(task.model)
        return task

    def record(step, scalars):
        seen[step] = {"main": models[0].main.detach().clone(), "side": models[0].side.detach().clone(),
                      "grad_norm": scalars["grad_norm"]}

    return keeping, record, seen


def test_a_parameter_without_gradient_in_a_step_is_not_moved_by_that_step(tmp_path):
    """Gradients are set to None after each step, not zeroed: a parameter the step's loss does not reach
    (a head that only some frames train) is skipped by AdamW, so neither its momentum from earlier
    steps nor weight decay moves it. A zeroed gradient would be stepped: exp_avg alone moves it."""
    def side_only_in_the_first_step(model, batch, call):
        main = (model.main * batch.x).sum()
        return main + (model.side * batch.x).sum() if call == 1 else main

    build, record, seen = _after_each_step(_builder(side_only_in_the_first_step))
    train(_config(3), build, tmp_path / "run", progress=False, on_step_end=record)
    assert not torch.equal(seen[1]["side"], torch.ones(2))  # step 1 trained it
    assert torch.equal(seen[3]["side"], seen[1]["side"])  # steps 2 and 3 left it alone, bit for bit
    assert not torch.equal(seen[3]["main"], seen[1]["main"])  # while they did train the rest


def test_an_lr_0_group_is_left_out_of_the_gradient_clip(tmp_path):
    """An lr-0 group (stage 2's VQ-VAE decoder: in the graph, never updated) still receives gradient;
    counted in the clip norm, its large gradient would shrink every other group's step. Here it is
    10^9 times the trained group's, which is far below the clip of 1.0: the logged norm
    must be the trained group's alone and the trained step AdamW's full one (lr |g| / (|g| + eps))."""
    def small_main_huge_side(model, batch, call):
        return 1e-3 * (model.main * batch.x).sum() + 1e6 * (model.side * batch.x).sum()

    build, record, seen = _after_each_step(_builder(small_main_huge_side, side_lr_scale=0.0))
    train(_config(1, weight_decay=0.0), build, tmp_path / "run", progress=False, on_step_end=record)
    main_grad = 1e-3  # d/d main of 1e-3 * main . ones, per element
    assert seen[1]["grad_norm"] == pytest.approx(main_grad * math.sqrt(2), rel=1e-6)
    full_step = 0.1 * main_grad / (main_grad + 1e-8)
    torch.testing.assert_close(seen[1]["main"], torch.full((2,), 1.0 - full_step), rtol=0, atol=1e-6)
    assert torch.equal(seen[1]["side"], torch.ones(2))  # lr 0: never updated


def test_a_non_finite_gradient_names_the_step_it_happened_in(tmp_path):
    """The loss stays finite (sqrt(0) = 0) while its gradient is infinite (1 / (2 sqrt(0))), in the
    second step: the error names step 2, counted from 1 like every step in logs and checkpoints, and
    the checkpoint of step 1 as the last good one."""
    def infinite_gradient_in_step_2(model, batch, call):
        loss = (model.main * batch.x).sum()
        return loss + torch.sqrt(model.main - model.main.detach()).sum() if call == 2 else loss

    run = tmp_path / "run"
    with pytest.raises(NonFiniteLossError) as error:
        train(_config(3), _builder(infinite_gradient_in_step_2), run, progress=False)
    message = str(error.value)
    assert "non-finite gradient norm at step 2 (losses finite" in message, message
    assert f"last good checkpoint: {run / CHECKPOINTS_DIR / 'step_00000001'}" in message, message
    assert [s for s, _ in list_checkpoints(run / CHECKPOINTS_DIR)] == [1]


def test_a_resume_on_another_process_count_reseeds_rank_r_with_seed_plus_7919_times_r_plus_1_plus_step(tmp_path):
    """The old per-rank streams cannot be reproduced on another process count (checkpoint.py restores
    them only on the same count), so the loop reseeds python, numpy and torch on every rank with
    seed + 7919 (rank + 1) + step. This pins that rule: a run resumed onto another process count is
    then reproducible from (seed, rank, step) alone, across versions of the code. (What is seen here:
    the streams as the task's `prepare` finds them, right after the reseed.)"""
    seeds = []

    def prepare(model, device, run_dir):
        seeds.append({"torch": torch.initial_seed(), "python": random.random(), "numpy": np.random.random()})

    def loss_fn(model, batch, call):
        return (model.main * batch.x).sum() + (model.side * batch.x).sum()

    run = tmp_path / "run"
    train(_config(2), _builder(loss_fn, prepare=prepare), run, progress=False)
    # As if step 2 had been written by a 2-process run: its trainer.json says so (the manifest follows).
    checkpoint = list_checkpoints(run / CHECKPOINTS_DIR)[-1][1]
    trainer = json.loads((checkpoint / TRAINER_FILE).read_text())
    (checkpoint / TRAINER_FILE).write_text(json.dumps({**trainer, "world_size": 2}))
    (checkpoint / MANIFEST_FILE).unlink()  # the manifest covers the other files, not itself
    (checkpoint / MANIFEST_FILE).write_text(manifest_text(checkpoint, 2))
    train(_config(3), _builder(loss_fn, prepare=prepare), run, resume="latest", progress=False)
    seed, rank, step = 0, 0, 2
    expected = seed + 7919 * (rank + 1) + step
    assert seeds[0]["torch"] == seed  # the fresh run's rank 0: seed + 7919 * rank
    assert seeds[1] == {"torch": expected, "python": random.Random(expected).random(),
                        "numpy": np.random.RandomState(expected).random_sample()}


class _ManyFrames(_Frames):
    def __len__(self) -> int:
        return 20


def test_a_non_finite_loss_names_at_most_16_of_the_steps_frames_and_says_how_many_there_were(tmp_path):
    """A global batch may hold thousands of frames: the error quotes the first 16 and the count; a
    step of one frame is quoted whole, without a count."""
    def nan_loss(model, batch, call):
        return (model.main * batch.x).sum() * float("nan")

    def many(config, info):
        task = _builder(nan_loss)(config, info)
        task.train_dataset = _ManyFrames()
        return task

    twenty = replace(_config(1), global_batch_size=20, micro_batch_size=20)
    with pytest.raises(NonFiniteLossError) as error:
        train(twenty, many, tmp_path / "twenty", progress=False)
    quoted = str(error.value).split("the step's frames (process 0): ")[1]
    assert quoted.endswith(", ... (20 in all)") and quoted.count("frame") == 16, quoted
    with pytest.raises(NonFiniteLossError) as error:
        train(_config(1), _builder(nan_loss), tmp_path / "one", progress=False)
    quoted = str(error.value).split("the step's frames (process 0): ")[1]
    assert "in all" not in quoted and quoted.count("frame") == 1, quoted


def test_under_fsdp2_the_loop_shards_every_unit_the_task_names_apart(tmp_path):
    """FSDP2 shards each of the task's shard units as its own module (only one unit's parameters are
    gathered at a time) and then the module it calls; the numbers are the same however it is sharded, so this
    looks at the structure of the model `train()` trained, in a real 2-process gloo run."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    worker = Path(__file__).resolve().parent / "loop_fsdp2_worker.py"
    outs = [tmp_path / f"rank{r}.json" for r in range(2)]
    procs = []
    for rank in range(2):
        env = {**subprocess_env(), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2",
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
        procs.append(subprocess.Popen([sys.executable, str(worker), str(tmp_path / "run"), str(outs[rank])], env=env))
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    for out in outs:
        # The model itself is not a root: the loop shards the module it calls (the loss module around it).
        assert json.loads(out.read_text()) == {"root": False, "0": True, "1": False, "2": True}
