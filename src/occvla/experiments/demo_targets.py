"""What "the model learns" means for the demo (issues 13 and 24): each target measured on the val frames
the evaluation scored, against what needs no model, and printed as met / not met.

References (no VLM): the ego-state-only and visible-scene meta-action classifiers
(eval/meta_action_classifiers.py), constant velocity (eval/baselines.py) and the ego-status MLP planner
(AD-MLP, eval/ego_status_planner.py), both trained on the train split; the VQ-VAE's own reconstruction
mIoU (the ceiling of any occupancy decoded through it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from occvla.data.cot import history_line
from occvla.data.records import FrameRecord, read_index, read_record
from occvla.eval.baselines import BaselineL2
from occvla.eval.ego_status_planner import future_BT2, plan_BT2, train_ego_status_planner
from occvla.eval.meta_action_classifiers import (
    ClassifierScore,
    majority_score,
    score_classifier,
    visible_scene_features,
)
from occvla.experiments.visual_control import SIGN_TEST_ALPHA, TIE_M, PairedL2
from occvla.metrics import PlanningL2Metric

HISTORY_COPY_TARGET_PCT = 95.0
DISTINCT_ACTIONS_TARGET = 3
MAJORITY_MARGIN_PTS = 15.0  # meta both-right at least this many points above the majority action's share
PLANNING_MARGIN = 0.10  # ST-P3 average L2 at least 10 % below constant velocity
VQVAE_MIOU_TARGET_PCT = 60.0
CAR_IOU_TARGET_PCT = 25.0
SCORED_FRAMES_TARGET = 100  # fewer cannot tell 3 actions from 1, or a 15-point margin from noise


@dataclass(frozen=True)
class Target:
    name: str
    measured: str
    goal: str
    met: bool | None  # None: could not be measured here


@dataclass(frozen=True)
class References:
    classifiers: tuple[ClassifierScore, ...]
    ego_status_mlp_l2_m: float | None  # ST-P3 average on the model's planning frames
    constant_velocity_l2_m: float | None
    vqvae_miou_pct: float | None
    vqvae_frames: int


def read_predictions(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def history_copy(predictions: Sequence[dict]) -> tuple[float | None, int]:
    """% of frames whose generated History line equals the target's (the prompt's past action)."""
    pairs = [(history_line(p["text"]), history_line(p.get("gt_text") or "")) for p in predictions]
    pairs = [(g, t) for g, t in pairs if t is not None]
    if not pairs:
        return None, 0
    return 100.0 * sum(g == t for g, t in pairs) / len(pairs), len(pairs)


def distinct_meta_actions(predictions: Sequence[dict]) -> int:
    return len({(p["meta_action"]["velocity"], p["meta_action"]["direction"])
                for p in predictions if p.get("meta_action_parsed")})


@dataclass(frozen=True)
class ClassPrecision:
    velocity: str
    precision_pct: float | None  # None: never predicted
    share_pct: float  # of the scored frames' labels
    predicted: int


def velocity_precisions(predictions: Sequence[dict]) -> list[ClassPrecision]:
    """Per velocity class of the labels: the share of frames it labels, and the precision of the model's
    predictions of it (parsed predictions on labelled frames only)."""
    pairs = [(p["meta_action"]["velocity"], p["gt_meta_action"]["velocity"]) for p in predictions
             if p.get("meta_action_parsed") and p.get("gt_meta_action")]
    rows = []
    for velocity in sorted({gt for _, gt in pairs}):
        said = [gt for pred, gt in pairs if pred == velocity]
        share = 100.0 * sum(gt == velocity for _, gt in pairs) / len(pairs)
        rows.append(ClassPrecision(velocity, 100.0 * sum(gt == velocity for gt in said) / len(said) if said else None,
                                   share, len(said)))
    return rows


def _records(split_dir: Path) -> list[FrameRecord]:
    return [read_record(split_dir, e.sample_token) for e in read_index(split_dir).entries]


def ego_status_l2(train: Sequence[FrameRecord], scored: Sequence[FrameRecord]) -> float | None:
    """ST-P3 average L2 of the AD-MLP planner on `scored` (full-future frames count, as for the model)."""
    if not scored:
        return None
    planner = train_ego_status_planner(train)
    metric = PlanningL2Metric(sync=False)
    metric.update(plan_BT2(planner, scored), *future_BT2(scored))
    result = metric.compute()
    return None if result.l2_mean_upto_horizon_m is None else result.l2_mean_upto_horizon_m.avg


def references(prepared: Path, predictions: Sequence[dict], world_seed: int, frames_per_scene: int,
               baselines: Sequence[BaselineL2], vqvae: tuple[int, dict[str, float]] | None,
               world_version: int = 1) -> References:
    """The no-model references on the frames the evaluation predicted (`predictions`); the world is
    re-simulated from (world_seed, frames_per_scene, world_version) for its visible scene features."""
    train = _records(Path(prepared) / "train")
    predicted = {p["sample_token"] for p in predictions}
    val = [r for r in _records(Path(prepared) / "val") if r.sample_token in predicted]
    features = visible_scene_features(world_seed, frames_per_scene, train + val, world_version)
    classifiers = (score_classifier("ego state only", train, val),
                   score_classifier("visible scene + ego state", train, val, features),
                   majority_score(train, val))
    constant = next((b.result for b in baselines if b.name == "constant velocity"), None)
    constant_l2 = None if constant is None or constant.l2_mean_upto_horizon_m is None else \
        constant.l2_mean_upto_horizon_m.avg
    frames, scalars = vqvae if vqvae is not None else (0, {})
    return References(classifiers, ego_status_l2(train, [r for r in val if r.has_full_future]), constant_l2,
                      scalars.get("occ_miou_pct"), frames)


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} %"


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


def targets(scalars: Mapping[str, float], predictions: Sequence[dict], refs: References,
            visual: PairedL2 | None = None) -> list[Target]:
    """`scalars`: the evaluation's (EvalResults.scalars()) on the frames of `predictions`; `visual`: the
    model paired frame by frame with its head without the visual vector (experiments/visual_control.py),
    None: not measured."""
    copy_pct, copy_frames = history_copy(predictions)
    ego_only, majority = refs.classifiers[0], refs.classifiers[-1]
    both = scalars.get("meta_overall_acc_pct")
    distinct = distinct_meta_actions(predictions)
    precisions = velocity_precisions(predictions)
    l2 = scalars.get("l2_mean_upto_avg_m")
    const, mlp = refs.constant_velocity_l2_m, refs.ego_status_mlp_l2_m
    car = scalars.get("occ_iou_car_pct")

    def known(*values) -> bool:
        return all(v is not None for v in values)

    above_share = [c for c in precisions if c.precision_pct is not None and c.precision_pct > c.share_pct]
    return [
        Target("val frames scored", str(len(predictions)), f">= {SCORED_FRAMES_TARGET}",
               len(predictions) >= SCORED_FRAMES_TARGET),
        Target("generated History line = the prompt's past action", f"{_pct(copy_pct)} of {copy_frames} frames",
               f">= {HISTORY_COPY_TARGET_PCT:.0f} %", copy_pct >= HISTORY_COPY_TARGET_PCT if known(copy_pct) else None),
        Target("meta action both right, above the majority action's share",
               f"{_pct(both)} vs {_pct(majority.both_right_pct)} ({majority.name})",
               f">= share + {MAJORITY_MARGIN_PTS:.0f} points",
               both >= majority.both_right_pct + MAJORITY_MARGIN_PTS if known(both) else None),
        Target("meta action both right, above the ego-state-only classifier",
               f"{_pct(both)} vs {_pct(ego_only.both_right_pct)} ({ego_only.frames} frames)", "model > classifier",
               both > ego_only.both_right_pct if known(both) else None),
        Target("distinct meta actions predicted on val", str(distinct), f">= {DISTINCT_ACTIONS_TARGET}",
               distinct >= DISTINCT_ACTIONS_TARGET),
        Target("each velocity class's precision above its share",
               "; ".join(f"{c.velocity} {_pct(c.precision_pct)} vs {c.share_pct:.1f} % ({c.predicted} said)"
                         for c in precisions) or "-",
               "every class", len(above_share) == len(precisions) if precisions else None),
        Target("planning L2 (ST-P3 avg) vs constant velocity", f"{_m(l2)} vs {_m(const)}",
               f"<= {1 - PLANNING_MARGIN:.2f} x constant velocity",
               l2 <= (1 - PLANNING_MARGIN) * const if known(l2, const) else None),
        Target("planning L2 (ST-P3 avg) vs the ego-status MLP (AD-MLP)", f"{_m(l2)} vs {_m(mlp)}", "below",
               l2 < mlp if known(l2, mlp) else None),
        Target("the visual vector does work: the head without it is worse (paired per frame)",
               "-" if visual is None else visual.describe(),
               f"mean difference > 0 and without worse on more frames, one-sided sign test p < {SIGN_TEST_ALPHA:g} "
               f"(ties within {TIE_M * 1000:g} mm dropped)",
               None if visual is None else visual.without_is_worse),
        Target("VQ-VAE reconstruction mIoU (tiny grid)", f"{_pct(refs.vqvae_miou_pct)} on {refs.vqvae_frames} frames",
               f">= {VQVAE_MIOU_TARGET_PCT:.0f} %",
               refs.vqvae_miou_pct >= VQVAE_MIOU_TARGET_PCT if known(refs.vqvae_miou_pct) else None),
        Target("predicted-occupancy car IoU", _pct(car), f">= {CAR_IOU_TARGET_PCT:.0f} %",
               car >= CAR_IOU_TARGET_PCT if known(car) else None),
    ]


def render_targets(rows: Sequence[Target], refs: References) -> str:
    verdict = {True: "met", False: "not met", None: "not measured"}
    lines = ["| target | measured | goal | |", "| --- | --- | --- | --- |"]
    lines += [f"| {t.name} | {t.measured} | {t.goal} | {verdict[t.met]} |" for t in rows]
    lines += ["", "Meta-action references (no VLM; trained on the train split, scored on the same val frames):", "",
              "| reference | velocity (%) | direction (%) | both right (%) | frames |",
              "| --- | ---: | ---: | ---: | ---: |"]
    lines += [f"| {c.name} | {c.velocity_acc_pct:.1f} | {c.direction_acc_pct:.1f} | {c.both_right_pct:.1f} | {c.frames} |"
              for c in refs.classifiers]
    return "\n".join(lines)
