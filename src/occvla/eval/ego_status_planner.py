"""An ego-status-only planner (AD-MLP): the baseline of "Rethinking the Open-Loop Evaluation of End-to-End
Autonomous Driving in nuScenes" (Zhai et al., 2023), which showed that an MLP given only the ego's past
trajectory and state matches camera-based planners on nuScenes' open-loop L2. A planner that reads the
images should beat it; the report puts it beside the model on the same val frames.

Input (per frame, current ego frame): the 4 history waypoints, their valid flags, velocity and
acceleration: 16 numbers, standardised with the train split's mean and spread. Output: the 6 future
waypoints (12 numbers). Trained on the train split's frames with an L1 loss on the valid waypoints
(the AD-MLP paper's loss), full batch, Adam, a fixed seed and a fixed number of epochs: deterministic on
a CPU for a given split.

Shape legend: B frames, T future waypoints (6 at 0.5 s), 2 = (x forward, y left) metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from occvla.constants import FUTURE_STEPS
from occvla.data.records import FrameRecord


@dataclass(frozen=True)
class EgoStatusPlannerConfig:
    hidden: int = 256
    layers: int = 3  # hidden layers
    epochs: int = 400
    lr: float = 1e-3
    seed: int = 0


def ego_status_values(record: FrameRecord) -> list[float]:
    """History waypoints, their valid flags, velocity, acceleration: what the ego knows of itself (16)."""
    return [*(v for point in record.ego_history for v in point), *(float(f) for f in record.history_valid),
            *record.velocity, *record.acceleration]


def ego_status_B16(records: Sequence[FrameRecord]) -> torch.Tensor:
    rows = [ego_status_values(r) for r in records]
    return torch.tensor(rows, dtype=torch.float32).reshape(len(records), -1)


def future_BT2(records: Sequence[FrameRecord]) -> tuple[torch.Tensor, torch.Tensor]:
    future = torch.tensor([r.ego_future for r in records], dtype=torch.float32).reshape(len(records), FUTURE_STEPS, 2)
    valid = torch.tensor([r.future_valid for r in records], dtype=torch.bool).reshape(len(records), FUTURE_STEPS)
    return future, valid


class EgoStatusPlanner(nn.Module):
    def __init__(self, config: EgoStatusPlannerConfig, mean_16: torch.Tensor, std_16: torch.Tensor):
        super().__init__()
        widths = [mean_16.numel(), *[config.hidden] * config.layers]
        blocks: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        self.mlp = nn.Sequential(*blocks, nn.Linear(widths[-1], FUTURE_STEPS * 2))
        self.register_buffer("mean_16", mean_16)
        self.register_buffer("std_16", std_16)

    def forward(self, status_B16: torch.Tensor) -> torch.Tensor:
        return self.mlp((status_B16 - self.mean_16) / self.std_16).view(-1, FUTURE_STEPS, 2)


def train_ego_status_planner(train: Sequence[FrameRecord],
                             config: EgoStatusPlannerConfig = EgoStatusPlannerConfig()) -> EgoStatusPlanner:
    """Fit on every train frame with at least one valid future waypoint."""
    train = [r for r in train if any(r.future_valid)]
    if not train:
        raise ValueError("ego-status planner: no train frame has a future waypoint")
    x = ego_status_B16(train)
    target, valid = future_BT2(train)
    # A feature constant over the split (e.g. every history flag True) is left unscaled, not divided by 0.
    std = x.std(dim=0, unbiased=False)
    std = torch.where(std > 1e-6, std, torch.ones_like(std))
    generator_state = torch.random.get_rng_state()  # train without moving the caller's RNG
    torch.manual_seed(config.seed)
    try:
        planner = EgoStatusPlanner(config, x.mean(dim=0), std)
        optimizer = torch.optim.Adam(planner.parameters(), lr=config.lr)
        weight = valid[..., None].float()
        for _ in range(config.epochs):
            optimizer.zero_grad()
            loss = ((planner(x) - target).abs() * weight).sum() / weight.sum().clamp(min=1.0)
            loss.backward()
            optimizer.step()
    finally:
        torch.random.set_rng_state(generator_state)
    return planner.eval()


@torch.no_grad()
def plan_BT2(planner: EgoStatusPlanner, records: Sequence[FrameRecord]) -> torch.Tensor:
    return planner(ego_status_B16(records))
