"""Does the planning head's pooled visual vector do any work? The controlled comparison (issue 24):
a second stage 3 from the same stage 2, with the same budget, seed and cached meta actions, whose head
is built without the visual input (`PlanningHeadConfig.use_visual` off, `use_visual=false`), scored
on the same val frames with the same meta actions, and paired frame by frame with the model's own plans.

Why its planning needs no VLM pass: stage 3 trains the planning head alone, so both stage-3 models hold
stage 2's VLM bit for bit (`check_same_vlm` refuses a pair that does not) and greedy decoding gives
them the same chain of thought per frame; the evaluation already wrote the model's (predictions.jsonl).
The control's waypoints are `OccVLA.plan` (what `predict` does after generating) on the meta action
parsed from that text (`parse_meta_action`, as `predict` parses), on the batches the evaluation builds
(`dataset_config_for(..., COT)` with a prompt on every key frame). The head without the visual input
reads only the pooled vector's shape, so this is `predict`'s plan without the CoT generation
(tests/experiments/test_visual_control.py checks it against `predict`).

The judgement ("the head without it is worse"): over the frames with all 6 future waypoints (the ST-P3
set), each frame's ST-P3 average L2 (the mean of the 1 s, 2 s, 3 s mean-up-to-horizon errors; its mean
over frames is the evaluation's `l2_mean_upto_avg_m`), the control's minus the model's. Met when the
mean difference is > 0 and the control is worse on significantly more frames than it is better: a
one-sided sign test, p < `SIGN_TEST_ALPHA`, frames within `TIE_M` counted as ties and dropped. Frames of
one scene are correlated, so the p-value is optimistic; the sign count and the mean are shown beside it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from occvla.atomic_write import write_text_atomic
from occvla.core.meta_action import parse_meta_action
from occvla.data.dataset import DrivingDataset, collate_driving
from occvla.data.dataset_options import TextTask
from occvla.eval.trained_model import TrainedModel, dataset_config_for
from occvla.metrics import PlanningL2Metric, PlanningL2Result
from occvla.metrics.horizons import HORIZON_WAYPOINTS
from occvla.metrics.planning import full_future_frames, l2_mean_upto_horizon, l2_per_waypoint
from occvla.train.plan_cache import PLAN_CACHE_FILE

NO_VISUAL_SWITCH = {"use_visual": False}  # the TrainConfig field the control's stage 3 sets
SIGN_TEST_ALPHA = 0.05
TIE_M = 0.001  # per-frame differences within 1 mm are ties


class VisualControlError(ValueError):
    """The control cannot be compared with the model (another VLM, a head that reads the visual vector,
    frames the evaluation did not predict); the message names the checkpoint or the frame."""


@dataclass(frozen=True)
class PairedL2:
    """Per-frame ST-P3 average L2 of the model and of its head without the visual vector, paired."""

    with_visual_m: float  # mean over the paired frames: the evaluation's l2_mean_upto_avg_m
    without_visual_m: float
    frames: int
    worse: int  # frames on which the head without the visual vector is worse by more than TIE_M
    better: int
    ties: int

    @property
    def mean_difference_m(self) -> float:
        """Without minus with, metres: > 0 when the visual vector helps on average."""
        return self.without_visual_m - self.with_visual_m

    @property
    def sign_test_p(self) -> float:
        """One-sided: P(at least `worse` of the untied frames worse | worse and better equally likely)."""
        n = self.worse + self.better
        if n == 0:
            return 1.0
        return sum(math.comb(n, k) for k in range(self.worse, n + 1)) / 2**n

    @property
    def without_is_worse(self) -> bool:
        return self.mean_difference_m > 0 and self.sign_test_p < SIGN_TEST_ALPHA

    def describe(self) -> str:
        return (f"{self.without_visual_m:.3f} m without vs {self.with_visual_m:.3f} m with; without worse on "
                f"{self.worse}, better on {self.better}, tied on {self.ties} of {self.frames} frames; mean "
                f"difference {self.mean_difference_m:+.3f} m, sign test p = {self.sign_test_p:.2g}")


def per_frame_stp3_l2(pred_BT2: torch.Tensor, gt_BT2: torch.Tensor, future_valid_BT: torch.Tensor) -> torch.Tensor:
    """(N,) float64: each full-future frame's ST-P3 average L2 (the other frames dropped), in the order given."""
    keep_B = full_future_frames(future_valid_BT)
    l2_NT = l2_per_waypoint(pred_BT2[keep_B].double(), gt_BT2[keep_B].double())
    return torch.stack([l2_mean_upto_horizon(l2_NT, k) for k in HORIZON_WAYPOINTS], dim=-1).mean(dim=-1)


def paired_l2(with_N: torch.Tensor, without_N: torch.Tensor) -> PairedL2:
    if with_N.shape != without_N.shape or with_N.ndim != 1 or with_N.numel() == 0:
        raise VisualControlError(f"paired L2 needs two equal non-empty (N,) vectors, got {tuple(with_N.shape)} "
                                 f"and {tuple(without_N.shape)}")
    diff_N = without_N.double() - with_N.double()
    return PairedL2(with_visual_m=float(with_N.double().mean()), without_visual_m=float(without_N.double().mean()),
                    frames=int(diff_N.numel()), worse=int((diff_N > TIE_M).sum()), better=int((diff_N < -TIE_M).sum()),
                    ties=int((diff_N.abs() <= TIE_M).sum()))


def seed_plan_cache(run_dir: Path, sibling_run: Path) -> bool:
    """Copy the sibling stage 3's meta-action cache into `run_dir` (the same stage 2 predicts the same
    actions: stage 3 checks the cache's source fingerprint and rebuilds it if it were another's)."""
    source, target = Path(sibling_run) / PLAN_CACHE_FILE, Path(run_dir) / PLAN_CACHE_FILE
    if not source.is_file() or target.is_file():
        return False
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, source.read_text())
    return True


def check_same_vlm(model: TrainedModel, control: TrainedModel) -> None:
    """Every parameter and buffer outside the planning head equal, and the control's head without the
    visual input: only then are the model's generated meta actions the control's own."""
    if control.model.config.planning.use_visual:
        raise VisualControlError(f"{control.checkpoint}: its planning head reads the visual vector (use_visual "
                                 "is on); the control must be trained with use_visual=false")
    ours, theirs = model.model.state_dict(), control.model.state_dict()
    outside = sorted(k for k in set(ours) | set(theirs) if not k.startswith("planning_head."))
    differing = [k for k in outside if k not in ours or k not in theirs or not torch.equal(ours[k], theirs[k])]
    if differing:
        raise VisualControlError(f"{control.checkpoint} and {model.checkpoint} hold different VLMs ({len(differing)} "
                                 f"tensors differ, first {differing[0]}): the control must be a stage 3 from the "
                                 "model's own stage 2")


@dataclass(frozen=True)
class ControlPlans:
    result: PlanningL2Result  # the control's planning L2 on the frames, both conventions
    paired: PairedL2


def plan_control(model: TrainedModel, control: TrainedModel, split_dir: Path, predictions: Sequence[dict],
                 max_frames: int = 0, batch_size: int = 8) -> ControlPlans:
    """The control's planning on the evaluation's frames (`predictions`: its predictions.jsonl rows, in
    its frame order; `max_frames` as the evaluation's, 0 = all), paired with the model's waypoints."""
    check_same_vlm(model, control)
    head = control.model
    device = next(head.parameters()).device
    dataset_config = replace(dataset_config_for(head.config, (TextTask.COT,)), cot_on_every_frame=True)
    dataset = DrivingDataset(Path(split_dir), dataset_config, control.tokenizer)
    frames = list(range(len(dataset)))[: max_frames or None]
    by_token = {p["sample_token"]: p for p in predictions}
    metric = PlanningL2Metric(sync=False)
    with_rows, without_rows = [], []
    for start in range(0, len(frames), batch_size):
        chunk = frames[start : start + batch_size]
        batch = collate_driving([dataset[i] for i in chunk], dataset.pad_token_id).to(device)
        rows = []
        for token in batch.sample_tokens:
            if token not in by_token:
                raise VisualControlError(f"{split_dir}: frame {token} has no prediction in the evaluation's "
                                         "predictions (another split, or fewer frames evaluated)")
            rows.append(by_token[token])
        actions = [parse_meta_action(r["text"]).action for r in rows]
        velocity_B = torch.tensor([int(a.velocity) for a in actions], dtype=torch.long, device=device)
        direction_B = torch.tensor([int(a.direction) for a in actions], dtype=torch.long, device=device)
        unread_BD = torch.zeros(len(chunk), head.config.planning.visual_dim, device=device)
        with torch.no_grad():
            plans_BT2 = head.plan(batch.observation, velocity_B, direction_B, unread_BD).float()
        targets = batch.targets
        metric.update(plans_BT2, targets.ego_future_BT2, targets.future_valid_BT)
        ours_BT2 = torch.tensor([r["waypoints"] for r in rows], dtype=torch.float32, device=device)
        with_rows.append(per_frame_stp3_l2(ours_BT2, targets.ego_future_BT2, targets.future_valid_BT))
        without_rows.append(per_frame_stp3_l2(plans_BT2, targets.ego_future_BT2, targets.future_valid_BT))
    if not frames:
        raise VisualControlError(f"{split_dir}: no frames to plan")
    return ControlPlans(metric.compute(), paired_l2(torch.cat(with_rows), torch.cat(without_rows)))

