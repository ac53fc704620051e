"""Open-loop planning L2 in the two conventions of the field, named so they cannot be confused.

Shape legend: B frames, T future waypoints (6 at 0.5 s), 2 = (x forward, y left) in metres.

The two conventions differ in what they average *and* in which frames they score (`PlanningFrameSet`):

* **ST-P3 style** — `l2_mean_upto_horizon(l2_T, k)` = mean(l2_T[:k]), with `l2_T[t]` the mean over
  the frames with all T future waypoints (VAD's `fut_valid_flag`) of ||pred_t - gt_t||_2: the L2 "at
  2 s" is the mean of the errors at 0.5, 1.0, 1.5 and 2.0 s. Used by ST-P3, VAD, AD-MLP, BEV-Planner
  (VAD's `metric_stp3.py` slices `[:cur_time]` and averages). Smaller numbers for the same model.
* **UniAD style** — `l2_at_horizon(l2_T, k)` = l2_T[k - 1], the L2 at the waypoint at T, over UniAD's
  frame set: every key frame, `l2_T[t]` = (sum over frames of the step-t error, 0 where waypoint t
  is missing) / (number of frames). That is UniAD's `PlanningMetric`: `update` multiplies the squared
  error by `gt_trajs_mask` and adds every frame to `total`; `compute` divides the per-step sums by
  `total`. Near a scene's end the missing steps thus lower UniAD's number, as they do in its tables.

"1s/2s/3s" are waypoints 2, 4, 6 and "avg" the mean of the three reported values.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import torch

from occvla.constants import FUTURE_STEPS
from occvla.metrics.accumulator import SumAccumulator
from occvla.metrics.horizons import HORIZON_WAYPOINTS, HorizonValues


class PlanningFrameSet(StrEnum):
    """Which frames a planning convention scores; the value is what metrics.json holds."""

    FULL_FUTURE = "full_future"  # ST-P3 / VAD (and the any-collision rate)
    EVERY_FRAME = "every_frame"  # UniAD

    @property
    def description(self) -> str:
        """A phrase for a caption: what the frames are and how the missing waypoints count."""
        return _FRAME_SET_DESCRIPTIONS[self]


_FRAME_SET_DESCRIPTIONS = {
    PlanningFrameSet.FULL_FUTURE: f"the frames with all {FUTURE_STEPS} future waypoints (VAD's fut_valid_flag)",
    PlanningFrameSet.EVERY_FRAME: "every evaluated key frame (UniAD's PlanningMetric: a missing waypoint adds 0 "
    "to the L2 and collision sums and the frame stays in the denominator)",
}


# Each planning convention's frame set, keyed by the name metrics.json uses (L2 and collision alike).
CONVENTION_FRAME_SETS: dict[str, PlanningFrameSet] = {
    "st_p3": PlanningFrameSet.FULL_FUTURE,
    "uniad": PlanningFrameSet.EVERY_FRAME,
    "any_collision": PlanningFrameSet.FULL_FUTURE,
}


def l2_per_waypoint(pred_BT2: torch.Tensor, gt_BT2: torch.Tensor) -> torch.Tensor:
    """Euclidean distance per frame and waypoint, (B, T)."""
    return torch.linalg.vector_norm(pred_BT2 - gt_BT2, dim=-1)


def masked_l2_per_waypoint(pred_BT2: torch.Tensor, gt_BT2: torch.Tensor, future_valid_BT: torch.Tensor) -> torch.Tensor:
    """(B, T): the L2 where the waypoint exists, 0 where it is missing (UniAD's `gt_trajs_mask`).

    A fill, not a product with the mask: padding at a missing step may be NaN, and NaN * 0 is NaN."""
    return l2_per_waypoint(pred_BT2, gt_BT2).masked_fill(~future_valid_BT, 0.0)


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
    """(B,) bool: the frames whose every future waypoint is valid — the ST-P3 / VAD frame set."""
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
    # Missing future steps may hold padding (NaN, zeros); every valid step is scored (UniAD's frame set).
    for name, t in (("pred_BT2", pred_BT2), ("gt_BT2", gt_BT2)):
        if not torch.isfinite(t[future_valid_BT]).all():
            raise ValueError(f"{name} holds non-finite values at valid future waypoints")


@dataclass(frozen=True)
class PlanningL2Result:
    """Dataset-level planning L2 in metres. Each convention over its own frame set (module docstring);
    a value is None when its frame set is empty."""

    l2_mean_upto_horizon_m: HorizonValues | None  # ST-P3 style, the num_frames full-future frames
    l2_at_horizon_m: HorizonValues | None  # UniAD style, the num_frames_uniad frames
    l2_per_waypoint_m: tuple[float, ...] | None  # mean per waypoint over the full-future frames, t = 0.5 ... 3.0 s
    num_frames: int  # full-future frames (ST-P3 / VAD)
    num_frames_skipped: int  # frames with an incomplete future: outside the ST-P3 set, inside UniAD's
    # UniAD's per-step sums (a missing step adds 0) / num_frames_uniad.
    l2_per_waypoint_uniad_m: tuple[float, ...] | None = None
    # Every frame given to `update`. None only in a result read back from an evaluation written before
    # UniAD's frame set was scored: its l2_at_horizon_m is then over the num_frames full-future frames.
    num_frames_uniad: int | None = None

    def frames_in(self, frame_set: PlanningFrameSet) -> int:
        """How many frames the values of `frame_set` were computed on (an evaluation written before
        UniAD's frame set existed scored its UniAD values on the full-future frames)."""
        if frame_set is PlanningFrameSet.EVERY_FRAME and self.num_frames_uniad is not None:
            return self.num_frames_uniad
        return self.num_frames


class PlanningL2Metric(SumAccumulator):
    """Accumulates per-waypoint L2 sums over the full-future frames (ST-P3) and over every frame (UniAD)."""

    def __init__(self, process_group=None, sync: bool = True) -> None:
        super().__init__(process_group, sync)
        # float64 sums: exact enough that sharding across processes changes nothing visible.
        self._add_state("l2_sum_T", torch.zeros(FUTURE_STEPS, dtype=torch.float64))
        self._add_state("l2_sum_uniad_T", torch.zeros(FUTURE_STEPS, dtype=torch.float64))
        self._add_state("num_frames", torch.zeros((), dtype=torch.int64))
        self._add_state("num_skipped", torch.zeros((), dtype=torch.int64))

    def update(self, pred_BT2: torch.Tensor, gt_BT2: torch.Tensor, future_valid_BT: torch.Tensor) -> None:
        check_trajectories(pred_BT2, gt_BT2, future_valid_BT)
        self._follow(gt_BT2.device)
        l2_BT = masked_l2_per_waypoint(pred_BT2.double(), gt_BT2.double(), future_valid_BT)
        scored_B = full_future_frames(future_valid_BT)
        self._states["l2_sum_T"] += l2_BT[scored_B].sum(dim=0)
        self._states["l2_sum_uniad_T"] += l2_BT.sum(dim=0)
        self._states["num_frames"] += scored_B.sum()
        self._states["num_skipped"] += (~scored_B).sum()

    def compute(self) -> PlanningL2Result:
        s = self._reduced_states()
        n = int(s["num_frames"])
        skipped = int(s["num_skipped"])
        n_uniad = n + skipped
        l2_T = s["l2_sum_T"] / n if n else None
        uniad_T = s["l2_sum_uniad_T"] / n_uniad if n_uniad else None
        return PlanningL2Result(
            l2_mean_upto_horizon_m=None if l2_T is None else HorizonValues.from_three(
                tuple(float(l2_mean_upto_horizon(l2_T, k)) for k in HORIZON_WAYPOINTS)
            ),
            l2_at_horizon_m=None if uniad_T is None else HorizonValues.from_three(
                tuple(float(l2_at_horizon(uniad_T, k)) for k in HORIZON_WAYPOINTS)
            ),
            l2_per_waypoint_m=None if l2_T is None else tuple(float(v) for v in l2_T),
            num_frames=n,
            num_frames_skipped=skipped,
            l2_per_waypoint_uniad_m=None if uniad_T is None else tuple(float(v) for v in uniad_T),
            num_frames_uniad=n_uniad,
        )
