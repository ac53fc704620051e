"""The order in which samples are consumed, as a pure function of (seed, step, rank, world size).

Each optimizer step consumes one global batch of `G` samples: the next `G` entries of the current
epoch's permutation. The global batch is cut into `G / m` micro-batches of `m` samples; process `r`
of `W` takes micro-batches `r*A .. r*A + A - 1` (A = G / (m W) accumulation steps). So one process
with A = 4 and two processes with A = 2 run exactly the same micro-batches, and the data position
to checkpoint is just the step count. Epochs drop their last incomplete global batch.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler

# Mixes the epoch into the permutation seed; any odd constant far from small seeds works.
_EPOCH_SEED_STRIDE = 1_000_003


def epoch_permutation(num_samples: int, seed: int, epoch: int) -> list[int]:
    generator = torch.Generator().manual_seed(seed * _EPOCH_SEED_STRIDE + epoch)
    return torch.randperm(num_samples, generator=generator).tolist()


class GlobalBatchSampler(Sampler[list[int]]):
    """Yields this rank's micro-batches (lists of dataset indices) for steps [start_step, end_step)."""

    def __init__(
        self,
        num_samples: int,
        global_batch_size: int,
        micro_batch_size: int,
        rank: int,
        world_size: int,
        seed: int,
        start_step: int,
        end_step: int,
        shuffle: bool = True,
    ):
        if num_samples < global_batch_size:
            raise ValueError(
                f"the training split has {num_samples} samples, fewer than one global batch "
                f"(global_batch_size={global_batch_size})"
            )
        per_rank = global_batch_size // world_size
        if global_batch_size % (micro_batch_size * world_size):
            raise ValueError(
                f"global_batch_size {global_batch_size} is not a multiple of micro_batch_size x processes "
                f"({micro_batch_size} x {world_size})"
            )
        self.num_samples = num_samples
        self.global_batch_size = global_batch_size
        self.micro_batch_size = micro_batch_size
        self.rank = rank
        self.per_rank = per_rank
        self.seed = seed
        self.start_step = start_step
        self.end_step = end_step
        self.shuffle = shuffle
        self.steps_per_epoch = num_samples // global_batch_size
        self._cached_epoch = -1
        self._order: list[int] = []

    @property
    def accumulation_steps(self) -> int:
        return self.per_rank // self.micro_batch_size

    def step_indices(self, step: int) -> list[int]:
        """This rank's samples for optimizer step `step`, in micro-batch order."""
        epoch, within = divmod(step, self.steps_per_epoch)
        if epoch != self._cached_epoch:
            self._cached_epoch = epoch
            self._order = (
                epoch_permutation(self.num_samples, self.seed, epoch) if self.shuffle else list(range(self.num_samples))
            )
        begin = within * self.global_batch_size + self.rank * self.per_rank
        return self._order[begin : begin + self.per_rank]

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.end_step):
            mine = self.step_indices(step)
            for a in range(self.accumulation_steps):
                yield mine[a * self.micro_batch_size : (a + 1) * self.micro_batch_size]

    def __len__(self) -> int:
        return (self.end_step - self.start_step) * self.accumulation_steps
