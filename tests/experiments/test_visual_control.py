"""The head-without-the-visual-vector control (experiments/visual_control.py) on a micro world with a
tiny random-initialised OccVLA: its plans, made from the model's written predictions without a VLM pass,
are what `occvla eval` of the control checkpoint itself scores (the same VLM generates the same text);
another VLM or a head that reads the vector is refused; the pairing and the sign test by hand."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from occvla.cli import main as occvla_main
from occvla.data.tokenizer import load_tokenizer
from occvla.eval.results import PREDICTIONS_FILE
from occvla.eval.trained_model import load_trained_model, save_inference_checkpoint
from occvla.experiments.visual_control import (
    TIE_M,
    VisualControlError,
    check_same_vlm,
    paired_l2,
    plan_control,
)
from occvla.models.occvla import OccVLA
from occvla.models.presets import preset


def _tiny(split: Path, use_visual: bool) -> OccVLA:
    config = preset("tiny").with_tokenizer(load_tokenizer(split / "tokenizer"))
    return OccVLA(replace(config, planning=replace(config.planning, use_visual=use_visual)))


@pytest.fixture(scope="module")
def runs(micro_prepared, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("visual_control")
    torch.manual_seed(0)
    model = _tiny(micro_prepared / "train", use_visual=True)
    control = _tiny(micro_prepared / "train", use_visual=False)
    # The control is the model's VLM with its own head: every tensor outside the planning head copied.
    missing, unexpected = control.load_state_dict(
        {k: v for k, v in model.state_dict().items() if not k.startswith("planning_head.")}, strict=False)
    assert not unexpected and missing and all(k.startswith("planning_head.") for k in missing)
    save_inference_checkpoint(model, root / "model", "tiny")
    save_inference_checkpoint(control, root / "control", "tiny")
    val = micro_prepared / "val"
    for name in ("model", "control"):
        assert occvla_main(["eval", "--split", str(val), "--checkpoint", str(root / name), "--out",
                            str(root / f"eval_{name}"), "--max-questions", "1", "--pictures", "0", "--no-occupancy",
                            "--no-progress"]) == 0
    return {"root": root, "val": val, "model": root / "model", "control": root / "control"}


def _predictions(eval_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (eval_dir / PREDICTIONS_FILE).read_text().splitlines() if line.strip()]


def test_the_controls_plans_from_the_models_predictions_are_what_its_own_eval_scores(runs):
    model = load_trained_model(runs["model"], split_dir=runs["val"])
    control = load_trained_model(runs["control"], split_dir=runs["val"])
    ours = _predictions(runs["root"] / "eval_model")
    theirs = _predictions(runs["root"] / "eval_control")
    assert [p["text"] for p in ours] == [p["text"] for p in theirs]  # the same VLM wrote the same text
    plans = plan_control(model, control, runs["val"], ours)
    control_metrics = json.loads((runs["root"] / "eval_control" / "metrics.json").read_text())
    model_metrics = json.loads((runs["root"] / "eval_model" / "metrics.json").read_text())

    def stp3(metrics: dict) -> float:
        (value,) = [v for k, v in _flat(metrics) if k.endswith("l2_mean_upto_avg_m")]
        return value

    assert math.isclose(plans.paired.without_visual_m, stp3(control_metrics), rel_tol=0, abs_tol=1e-5)
    assert math.isclose(plans.paired.with_visual_m, stp3(model_metrics), rel_tol=0, abs_tol=1e-5)
    assert plans.paired.worse + plans.paired.better + plans.paired.ties == plans.paired.frames > 0


def _flat(tree, prefix=""):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _flat(value, f"{prefix}{key}.")
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield prefix.rstrip("."), float(tree)


def test_a_control_with_another_vlm_or_a_head_that_reads_the_vector_is_refused(runs):
    model = load_trained_model(runs["model"], split_dir=runs["val"])
    control = load_trained_model(runs["control"], split_dir=runs["val"])
    check_same_vlm(model, control)  # the pair the fixture made passes
    with pytest.raises(VisualControlError, match="reads the visual vector"):
        check_same_vlm(model, model)
    with torch.no_grad():
        next(p for n, p in control.model.named_parameters() if not n.startswith("planning_head.")).add_(1e-3)
    with pytest.raises(VisualControlError, match="hold different VLMs"):
        check_same_vlm(model, control)


def test_frames_the_evaluation_did_not_predict_are_refused(runs):
    model = load_trained_model(runs["model"], split_dir=runs["val"])
    control = load_trained_model(runs["control"], split_dir=runs["val"])
    ours = _predictions(runs["root"] / "eval_model")
    with pytest.raises(VisualControlError, match="has no prediction"):
        plan_control(model, control, runs["val"], ours[1:])


def test_pairing_counts_ties_within_a_millimetre_and_the_one_sided_sign_test():
    with_n = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0])
    without_n = torch.tensor([1.5, 1.2, 1.0 + TIE_M / 2, 0.9, 1.3])
    paired = paired_l2(with_n, without_n)
    assert (paired.worse, paired.better, paired.ties, paired.frames) == (3, 1, 1, 5)
    assert math.isclose(paired.sign_test_p, 5 / 16)  # P(X >= 3), X ~ Bin(4, 1/2)
    assert not paired.without_is_worse  # worse on average, but 3 of 4 is no evidence
    many = paired_l2(torch.ones(12), torch.full((12,), 1.1))
    assert many.sign_test_p == 1 / 2**12 and many.without_is_worse
    with pytest.raises(VisualControlError, match="two equal non-empty"):
        paired_l2(torch.ones(3), torch.ones(4))
