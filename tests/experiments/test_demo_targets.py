"""The demo's target table (issue 24's targets) on hand-made predictions: each row met exactly where its
rule says, and the per-class precision against the class's share."""

from __future__ import annotations

from dataclasses import replace

from occvla.eval.meta_action_classifiers import ClassifierScore
from occvla.experiments.demo_targets import References, targets, velocity_precisions
from occvla.experiments.visual_control import PairedL2


def _pred(said: str, truth: str, direction: str = "go straight") -> dict:
    history = "History: the ego vehicle kept its speed and went straight."
    return {"sample_token": f"{said}-{truth}", "text": history, "gt_text": history, "meta_action_parsed": True,
            "meta_action": {"velocity": said, "direction": direction},
            "gt_meta_action": {"velocity": truth, "direction": direction}}


def _refs(majority_both: float = 40.0, ego_both: float = 50.0) -> References:
    return References((ClassifierScore("ego state only", 60.0, 90.0, ego_both, 100),
                       ClassifierScore("visible scene + ego state", 70.0, 90.0, 60.0, 100),
                       ClassifierScore("majority (keep, go straight)", 40.0, 95.0, majority_both, 100)),
                      ego_status_mlp_l2_m=0.6, constant_velocity_l2_m=1.0, vqvae_miou_pct=61.0, vqvae_frames=32)


def test_velocity_precision_is_per_class_of_what_the_model_said_and_share_is_of_the_labels():
    preds = [_pred("keep", "keep")] * 3 + [_pred("keep", "decelerate")] + [_pred("decelerate", "decelerate")] * 2 \
        + [_pred("decelerate", "accelerate")] + [{**_pred("accelerate", "accelerate"), "meta_action_parsed": False}]
    rows = {r.velocity: r for r in velocity_precisions(preds)}  # the unparsed frame counts nowhere
    assert rows["keep"].precision_pct == 75.0 and rows["keep"].predicted == 4
    assert abs(rows["decelerate"].precision_pct - 200 / 3) < 1e-9
    assert rows["accelerate"].precision_pct is None and rows["accelerate"].predicted == 0
    assert abs(rows["keep"].share_pct - 300 / 7) < 1e-9 and abs(rows["accelerate"].share_pct - 100 / 7) < 1e-9


# the head without the visual vector worse on 30 of 40 frames, better on 5: sign test p ~ 1e-5
VISUAL_HELPS = PairedL2(with_visual_m=0.5, without_visual_m=0.6, frames=40, worse=30, better=5, ties=5)
VISUAL_TARGET = "the visual vector does work: the head without it is worse (paired per frame)"


def _table(preds, scalars, refs=None, visual=VISUAL_HELPS) -> dict[str, bool | None]:
    return {t.name: t.met for t in targets(scalars, preds, refs or _refs(), visual)}


def test_each_target_is_met_exactly_where_its_rule_says():
    good = [_pred("keep", "keep"), _pred("decelerate", "decelerate"), _pred("accelerate", "accelerate")] * 34
    scalars = {"meta_overall_acc_pct": 56.0, "l2_mean_upto_avg_m": 0.5, "occ_iou_car_pct": 25.0}
    met = _table(good, scalars)
    assert all(met.values()), met
    assert not _table(good[:99], scalars)["val frames scored"]
    # 15 points above the majority's 40 % share: 55 is not enough when the share is 41
    assert not _table(good, {**scalars, "meta_overall_acc_pct": 55.0},
                      _refs(majority_both=41.0))["meta action both right, above the majority action's share"]
    assert not _table(good, {**scalars, "occ_iou_car_pct": 24.9})["predicted-occupancy car IoU"]
    assert not _table(good, {**scalars, "l2_mean_upto_avg_m": 0.6})["planning L2 (ST-P3 avg) vs the ego-status MLP (AD-MLP)"]
    one_action = [_pred("keep", truth) for truth in ("keep", "decelerate", "accelerate")] * 34
    met = _table(one_action, scalars)
    assert not met["distinct meta actions predicted on val"]
    assert not met["each velocity class's precision above its share"]  # accelerate never said
    assert _table(good, {})["predicted-occupancy car IoU"] is None  # not measured, not "not met"
    assert _table(good, scalars, visual=None)[VISUAL_TARGET] is None
    # worse on average but not on significantly more frames (20 vs 15: p ~ 0.25), or better on average
    assert not _table(good, scalars, visual=replace(VISUAL_HELPS, worse=20, better=15))[VISUAL_TARGET]
    assert not _table(good, scalars, visual=replace(VISUAL_HELPS, without_visual_m=0.45))[VISUAL_TARGET]
