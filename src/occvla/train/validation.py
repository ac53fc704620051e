"""The periodic validation pass: mean loss terms plus the task's metrics on a few batches.

Each process takes its own `val_batches` micro-batches (rank-strided, spread evenly over the split,
the same every pass), loss terms are averaged over processes and the metric accumulators all-reduce
their own sums.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn
from torch.utils.data import DataLoader

from occvla.train.distributed import DistInfo, all_reduce_mean, gathered_for_inference
from occvla.train.task import StageTask


def _val_indices(num_samples: int, micro_batch: int, batches: int, info: DistInfo) -> list[list[int]]:
    """Every rank gets exactly `batches` micro-batches (wrapping round a small split), so the
    collective reductions below always line up. The samples are spread evenly over the split, not
    taken from its start: a split is stored scene by scene, frame by frame, so its first samples are
    a few frames of one scene (one meta action), which made validation accuracy a property of
    that scene."""
    total = batches * info.world_size * micro_batch
    out = []
    for b in range(batches):
        start = (b * info.world_size + info.rank) * micro_batch
        positions = range(start, start + micro_batch)
        if total <= num_samples:
            out.append([g * num_samples // total for g in positions])
        else:
            out.append([g % num_samples for g in positions])
    return out


def run_validation(
    task: StageTask,
    train_module: nn.Module,
    info: DistInfo,
    micro_batch: int,
    batches: int,
    autocast: torch.autocast | None,
) -> dict[str, float]:
    if task.val_dataset is None or len(task.val_dataset) == 0 or batches == 0:
        return {}
    loader = DataLoader(
        task.val_dataset,
        batch_sampler=_val_indices(len(task.val_dataset), micro_batch, batches, info),
        collate_fn=task.collate,
        num_workers=0,
    )
    metrics = task.make_val_metrics()
    sums: torch.Tensor | None = None
    names: list[str] = []
    count = 0
    with gathered_for_inference(train_module):
        for batch in loader:
            batch = batch.to(info.device)
            with autocast if autocast is not None else contextlib.nullcontext():
                out = train_module(batch)
                for metric in metrics:
                    metric.update(batch, task.model)
            names = ["loss", *sorted(out.terms)]
            values = torch.stack([out.total.detach().float()] + [out.terms[k].detach().float() for k in names[1:]])
            sums = values if sums is None else sums + values
            count += 1
    result: dict[str, float] = {}
    if sums is not None:
        means = all_reduce_mean(sums.cpu() / count).tolist()
        result.update(dict(zip(names, means, strict=True)))
    for metric in metrics:
        result.update(metric.compute())
    return result
