"""Meta-action accuracy (paper Table 4): velocity %, direction ("trajectory") %, their average,
and "overall" % = both right; plus the confusion matrices behind them.

Shape legend: B frames. Ids are those of `VelocityAction` / `DirectionAction`. One joint 18 x 18
confusion matrix (rows = ground truth, columns = prediction, joint id = velocity-major
`MetaAction.joint_id`) is accumulated; the velocity and direction matrices are its marginals, so
every reported number comes from one distributed-reduced state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from occvla.core.meta_action import (
    NUM_DIRECTION_ACTIONS,
    NUM_VELOCITY_ACTIONS,
    DirectionAction,
    MetaAction,
    VelocityAction,
)
from occvla.metrics.accumulator import PERCENT, SumAccumulator
from occvla.metrics.occupancy import confusion_matrix

NUM_JOINT_ACTIONS = NUM_VELOCITY_ACTIONS * NUM_DIRECTION_ACTIONS


@dataclass(frozen=True)
class MetaActionResult:
    """Accuracies in percent; None when no frame was scored. Recall per class is None for a class
    absent from the ground truth. Confusions: rows = ground truth, columns = prediction."""

    velocity_accuracy_pct: float | None
    direction_accuracy_pct: float | None
    average_pct: float | None  # (velocity + direction) / 2
    overall_pct: float | None  # velocity and direction both right
    velocity_recall_pct: dict[str, float | None]  # keyed by VelocityAction.text
    direction_recall_pct: dict[str, float | None]  # keyed by DirectionAction.text
    velocity_confusion: tuple[tuple[int, ...], ...]
    direction_confusion: tuple[tuple[int, ...], ...]
    num_frames: int
    num_unparsed: int  # predictions whose text held no readable meta action (scored as the fallback)


def _check_ids(name: str, ids_B: torch.Tensor, num_classes: int, batch: int) -> None:
    if ids_B.ndim != 1 or ids_B.shape[0] != batch:
        raise ValueError(f"{name} must have shape ({batch},), got {tuple(ids_B.shape)}")
    if ids_B.is_floating_point() or ids_B.dtype == torch.bool:
        raise ValueError(f"{name} must hold integer ids, got {ids_B.dtype}")
    if ids_B.numel() and (int(ids_B.min()) < 0 or int(ids_B.max()) >= num_classes):
        raise ValueError(f"{name} holds ids outside [0, {num_classes})")


def _recall(confusion: torch.Tensor, names: Sequence[str]) -> dict[str, float | None]:
    support = confusion.sum(dim=1)
    return {
        name: None if int(support[i]) == 0 else float(confusion[i, i]) / int(support[i]) * PERCENT
        for i, name in enumerate(names)
    }


class MetaActionAccuracyMetric(SumAccumulator):
    def __init__(self, process_group=None, sync: bool = True) -> None:
        super().__init__(process_group, sync)
        self._add_state(
            "joint_confusion", torch.zeros(NUM_JOINT_ACTIONS, NUM_JOINT_ACTIONS, dtype=torch.int64)
        )
        self._add_state("num_unparsed", torch.zeros((), dtype=torch.int64))

    def update(
        self,
        pred_velocity_B: torch.Tensor,
        pred_direction_B: torch.Tensor,
        gt_velocity_B: torch.Tensor,
        gt_direction_B: torch.Tensor,
        parsed_B: torch.Tensor | None = None,
    ) -> None:
        batch = gt_velocity_B.shape[0] if gt_velocity_B.ndim else 0
        _check_ids("pred_velocity_B", pred_velocity_B, NUM_VELOCITY_ACTIONS, batch)
        _check_ids("gt_velocity_B", gt_velocity_B, NUM_VELOCITY_ACTIONS, batch)
        _check_ids("pred_direction_B", pred_direction_B, NUM_DIRECTION_ACTIONS, batch)
        _check_ids("gt_direction_B", gt_direction_B, NUM_DIRECTION_ACTIONS, batch)
        if parsed_B is not None and (parsed_B.dtype != torch.bool or parsed_B.shape != gt_velocity_B.shape):
            raise ValueError(
                f"parsed_B must be bool of shape ({batch},), got {parsed_B.dtype} {tuple(parsed_B.shape)}"
            )
        self._follow(gt_velocity_B.device)
        pred_joint = pred_velocity_B.long() * NUM_DIRECTION_ACTIONS + pred_direction_B.long()
        gt_joint = gt_velocity_B.long() * NUM_DIRECTION_ACTIONS + gt_direction_B.long()
        self._states["joint_confusion"] += confusion_matrix(pred_joint, gt_joint, NUM_JOINT_ACTIONS)
        if parsed_B is not None:
            self._states["num_unparsed"] += (~parsed_B).sum()

    def update_from_actions(
        self,
        predicted: Sequence[MetaAction],
        gt_velocity_B: torch.Tensor,
        gt_direction_B: torch.Tensor,
        parsed: Sequence[bool] | None = None,
    ) -> None:
        """Same as `update`, from `Prediction.meta_actions` / `Prediction.meta_action_parsed`."""
        device = gt_velocity_B.device
        pred_v = torch.tensor([int(a.velocity) for a in predicted], dtype=torch.int64, device=device)
        pred_d = torch.tensor([int(a.direction) for a in predicted], dtype=torch.int64, device=device)
        parsed_B = None if parsed is None else torch.tensor(list(parsed), dtype=torch.bool, device=device)
        self.update(pred_v, pred_d, gt_velocity_B, gt_direction_B, parsed_B)

    def compute(self) -> MetaActionResult:
        s = self._reduced_states()
        joint = s["joint_confusion"]
        # joint[gv * D + gd, pv * D + pd] -> (gv, gd, pv, pd); marginals sum out the other factor.
        joint_4d = joint.reshape(
            NUM_VELOCITY_ACTIONS, NUM_DIRECTION_ACTIONS, NUM_VELOCITY_ACTIONS, NUM_DIRECTION_ACTIONS
        )
        velocity_confusion = joint_4d.sum(dim=(1, 3))
        direction_confusion = joint_4d.sum(dim=(0, 2))
        n = int(joint.sum())

        def pct(count: torch.Tensor) -> float | None:
            return None if n == 0 else float(count) / n * PERCENT

        velocity = pct(velocity_confusion.trace())
        direction = pct(direction_confusion.trace())
        return MetaActionResult(
            velocity_accuracy_pct=velocity,
            direction_accuracy_pct=direction,
            average_pct=None if n == 0 else (velocity + direction) / 2,
            overall_pct=pct(joint.trace()),
            velocity_recall_pct=_recall(velocity_confusion, [v.text for v in VelocityAction]),
            direction_recall_pct=_recall(direction_confusion, [d.text for d in DirectionAction]),
            velocity_confusion=tuple(tuple(int(v) for v in row) for row in velocity_confusion),
            direction_confusion=tuple(tuple(int(v) for v in row) for row in direction_confusion),
            num_frames=n,
            num_unparsed=int(s["num_unparsed"]),
        )
