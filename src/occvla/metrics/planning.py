"""Open-loop planning L2 in the two conventions of the field, named so they cannot be confused.

Shape legend: B frames, T future waypoints (6 at 0.5 s), 2 = (x forward, y left) in metres.

The two conventions (both computed from the same dataset-mean per-waypoint L2 vector `l2_T`,
where `l2_T[t]` = mean over frames of ||pred_t - gt_t||_2):

* **ST-P3 style** — `l2_mean_upto_horizon(l2_T, k)` = mean(l2_T[:k]): the L2 "at 2 s" is the mean
  of the errors at 0.5, 1.0, 1.5 and 2.0 s. Used by ST-P3, VAD, AD-MLP, BEV-Planner (VAD's
  `metric_stp3.py` slices `[:cur_time]` and averages). Smaller numbers for the same model.
* **UniAD style** — `l2_at_horizon(l2_T, k)` = l2_T[k - 1]: the L2 at the waypoint at T. UniAD's
  `planning_metrics.py` keeps a per-step vector and its report indexes `value[i]`.

"1s/2s/3s" are waypoints 2, 4, 6 and "avg" the mean of the three reported values. Only frames with
all T future waypoints valid count (VAD/AD-MLP's frame rule; UniAD instead keeps partial frames
with zero error on the missing steps, which lowers its numbers — we do not).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from occvla.constants import FUTURE_STEPS
from occvla.metrics.accumulator import SumAccumulator
from occvla.metrics.horizons import HORIZON_WAYPOINTS, HorizonValues


def l2_per_waypoint(pred_BT2: torch.Tensor, gt_BT2: torch.Tensor) -> torch.Tensor:
    """Euclidean distance per frame and waypoint, (B, T)."""
    return torch.linalg.vector_norm(pred_BT2 - gt_BT2, dim=-1)


def _check_waypoint(l2_T: torch.Tensor, waypoint: int) -> None:
    if not 1 <= waypoint <= l2_T.shape[-1]:
        raise ValueError(f"horizon waypoint {waypoint} is outside [1, {l2_T.shape[-1]}]")


def l2_at_horizon(l2_T: torch.Tensor, waypoint: int) -> torch.Tensor:
    """UniAD style: the L2 at the 1-based `waypoint` (last axis indexes waypoints)."""
    _check_waypoint(l2_T, waypoint)
    return l2_T[..., waypoint - 1]


def l2_mean_upto_horizon(l2_T: torch.Tensor, waypoint: int) -> torch.Tensor:
    """ST-P3 style: the mean L2 over waypoints 1 .. `waypoint` (1-based, inclusive)."""
    _check_waypoint(l2_T, waypoint)
    return l2_T[..., :waypoint].mean(dim=-1)


def full_future_frames(future_valid_BT: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the frames whose every future waypoint is valid — the only ones scored."""
    return future_valid_BT.all(dim=-1)


def check_trajectories(pred_BT2: torch.Tensor, gt_BT2: torch.Tensor, future_valid_BT: torch.Tensor) -> None:
    """ValueError naming the argument when shapes, dtypes or values are wrong."""
    expected = (FUTURE_STEPS, 2)
    for name, t in (("pred_BT2", pred_BT2), ("gt_BT2", gt_BT2)):
        if t.ndim != 3 or tuple(t.shape[1:]) != expected:
            raise ValueError(f"{name} must have shape (B, {FUTURE_STEPS}, 2), got {tuple(t.shape)}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if pred_BT2.shape != gt_BT2.shape:
        raise ValueError(f"pred_BT2 {tuple(pred_BT2.shape)} and gt_BT2 {tuple(gt_BT2.shape)} differ in shape")
    if future_valid_BT.dtype != torch.bool or tuple(future_valid_BT.shape) != tuple(gt_BT2.shape[:2]):
        raise ValueError(
            f"future_valid_BT must be bool of shape {tuple(gt_BT2.shape[:2])}, "
            f"got {future_valid_BT.dtype} {tuple(future_valid_BT.shape)}"
        )
    scored = full_future_frames(future_valid_BT)
    # Invalid future steps may hold padding (NaN, zeros); only the scored frames must be finite.
    for name, t in (("pred_BT2", pred_BT2), ("gt_BT2", gt_BT2)):
        if not torch.isfinite(t[scored]).all():
            raise ValueError(f"{name} holds non-finite values in frames with a full valid future")


@dataclass(frozen=True)
class PlanningL2Result:
    """Dataset-level planning L2 in metres. Both conventions; None when no frame was scored."""

    l2_mean_upto_horizon_m: HorizonValues | None  # ST-P3 style
    l2_at_horizon_m: HorizonValues | None  # UniAD style
    l2_per_waypoint_m: tuple[float, ...] | None  # dataset mean per waypoint, t = 0.5 ... 3.0 s
    num_frames: int  # frames scored (all future waypoints valid)
    num_frames_skipped: int  # frames with an incomplete future


class PlanningL2Metric(SumAccumulator):
    """Accumulates per-waypoint L2 sums over frames with a full valid future."""

    def __init__(self, process_group=None, sync: bool = True) -> None:
        super().__init__(process_group, sync)
        # float64 sums: exact enough that sharding across processes changes nothing visible.
        self._add_state("l2_sum_T", torch.zeros(FUTURE_STEPS, dtype=torch.float64))
        self._add_state("num_frames", torch.zeros((), dtype=torch.int64))
        self._add_state("num_skipped", torch.zeros((), dtype=torch.int64))

    def update(self, pred_BT2: torch.Tensor, gt_BT2: torch.Tensor, future_valid_BT: torch.Tensor) -> None:
        check_trajectories(pred_BT2, gt_BT2, future_valid_BT)
        self._follow(gt_BT2.device)
        scored_B = full_future_frames(future_valid_BT)
        l2_BT = l2_per_waypoint(pred_BT2[scored_B].double(), gt_BT2[scored_B].double())
        self._states["l2_sum_T"] += l2_BT.sum(dim=0)
        self._states["num_frames"] += scored_B.sum()
        self._states["num_skipped"] += (~scored_B).sum()

    def compute(self) -> PlanningL2Result:
        s = self._reduced_states()
        n = int(s["num_frames"])
        skipped = int(s["num_skipped"])
        if n == 0:
            return PlanningL2Result(None, None, None, num_frames=0, num_frames_skipped=skipped)
        l2_T = s["l2_sum_T"] / n
        return PlanningL2Result(
            l2_mean_upto_horizon_m=HorizonValues.from_three(
                tuple(float(l2_mean_upto_horizon(l2_T, k)) for k in HORIZON_WAYPOINTS)
            ),
            l2_at_horizon_m=HorizonValues.from_three(
                tuple(float(l2_at_horizon(l2_T, k)) for k in HORIZON_WAYPOINTS)
            ),
            l2_per_waypoint_m=tuple(float(v) for v in l2_T),
            num_frames=n,
            num_frames_skipped=skipped,
        )
