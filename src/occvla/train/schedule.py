"""Linear warm-up then cosine decay, as a pure function of the optimizer step.

The schedule holds no state beyond the step the trainer already checkpoints, so a resumed run sets
exactly the learning rates the uninterrupted run had. Each optimizer group carries its own peak
rate in `group["peak_lr"]` (the common rate times the group's scale; 0 for frozen-in-graph groups
such as the VQ-VAE decoder in stage 2, which therefore never moves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

PEAK_LR_KEY = "peak_lr"


def lr_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Multiplier on the peak rate for the update made at `step` (0-based).

    Warm-up ramps (step + 1) / warmup_steps so the very first update is already non-zero; after
    it, a half cosine goes from 1 down to `min_lr_ratio` at the last step (total_steps - 1).
    """
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(total_steps - 1 - warmup_steps, 1)
    progress = min((step - warmup_steps) / decay_steps, 1.0)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return min_lr_ratio + (1.0 - min_lr_ratio) * cosine


@dataclass(frozen=True)
class WarmupCosineSchedule:
    warmup_steps: int
    total_steps: int
    min_lr_ratio: float

    def apply(self, optimizer: torch.optim.Optimizer, step: int) -> float:
        """Set every group's lr for the update at `step`; returns the factor used."""
        factor = lr_factor(step, self.warmup_steps, self.total_steps, self.min_lr_ratio)
        for group in optimizer.param_groups:
            group["lr"] = group[PEAK_LR_KEY] * factor
        return factor

    def state_dict(self, step: int) -> dict[str, float | int | str]:
        return {
            "kind": "warmup_cosine",
            "step": step,
            "warmup_steps": self.warmup_steps,
            "total_steps": self.total_steps,
            "min_lr_ratio": self.min_lr_ratio,
        }
