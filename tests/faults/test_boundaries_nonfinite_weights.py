"""A checkpoint whose weights hold a NaN or an infinity (its SHA-256 matches: it was saved so) is
refused when it loads, naming the weights file and the tensor, by every reader: `occvla predict` and
`occvla eval` (exit 2) and a stage started from it with init_from (exit 1). Before, predict ran and
blamed the non-finite waypoints on "the inputs (ego state, images)"."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from occvla.cli import main
from occvla.data.tokenizer import load_tokenizer
from occvla.eval.trained_model import save_inference_checkpoint
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MODEL_FILE,
    CheckpointError,
    list_checkpoints,
    load_model_weights,
)
from occvla.models.occvla import OccVLA
from occvla.models.presets import preset

from .boundaries_world import micro_prepared

PLANNING_WEIGHT = "planning_head.mlp.0.weight"
QUERY_WEIGHT = "stream.queries_QD"  # the occupancy queries, outside every head


def _run_with(tmp_path: Path, name: str, value: float) -> tuple[Path, Path]:
    """A tiny OccVLA run (with its tokenizer) whose tensor `name` holds `value` at one element; returns
    (run, its weights file)."""
    tokenizer = load_tokenizer(micro_prepared() / "train" / "tokenizer")
    torch.manual_seed(0)
    model = OccVLA(preset("tiny").with_tokenizer(tokenizer))
    with torch.no_grad():
        model.state_dict()[name].view(-1)[3] = value
    run = tmp_path / f"run_{name}"
    save_inference_checkpoint(model, run, "tiny")
    tokenizer.save_pretrained(str(run / "tokenizer"))
    (_, checkpoint), = list_checkpoints(run / CHECKPOINTS_DIR)
    return run, checkpoint / MODEL_FILE


def _refusal(err: str, weights: Path, tensor: str) -> None:
    lines = [line for line in err.splitlines() if "non-finite values" in line]
    assert lines == [line for line in lines if f"{weights}: non-finite values (NaN or inf) in tensor(s) {tensor}:"
                     in line] and len(lines) == 1, err
    assert "inputs (ego state, images)" not in err


@pytest.mark.parametrize(("name", "value"), [(PLANNING_WEIGHT, float("nan")), (QUERY_WEIGHT, float("inf"))])
def test_loading_non_finite_weights_is_refused_naming_file_and_tensor(tmp_path, name, value):
    run, weights = _run_with(tmp_path, name, value)
    with pytest.raises(CheckpointError) as caught:
        load_model_weights(run)
    assert str(caught.value) == (f"{weights}: non-finite values (NaN or inf) in tensor(s) {name}: the weights are "
                                 "unusable (a diverged or corrupted run)")


def test_predict_refuses_nan_planning_head_weights_naming_them_not_the_inputs(tmp_path, capsys):
    run, weights = _run_with(tmp_path, PLANNING_WEIGHT, float("nan"))
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(run), "--split", str(micro_prepared() / "val"), "--frame", "0",
                 "--out", str(out)]) == 2
    captured = capsys.readouterr()
    _refusal(captured.err, weights, PLANNING_WEIGHT)
    assert captured.out == "" and not out.exists()


def test_eval_refuses_nan_planning_head_weights(tmp_path, capsys):
    run, weights = _run_with(tmp_path, PLANNING_WEIGHT, float("nan"))
    out = tmp_path / "eval"
    assert main(["eval", "--split", str(micro_prepared() / "val"), "--checkpoint", str(run), "--out", str(out),
                 "--no-progress"]) == 2
    _refusal(capsys.readouterr().err, weights, PLANNING_WEIGHT)
    assert not out.exists()


def test_a_stage_started_from_non_finite_weights_is_refused(tmp_path, capsys):
    run, weights = _run_with(tmp_path, QUERY_WEIGHT, float("inf"))
    out = tmp_path / "stage2"
    assert main(["train", "--config", "tiny", "--stage", "2", "--data", str(micro_prepared()), "--out", str(out),
                 "--no-progress", "--set", "max_steps=1", "--set", f"init_from={run}"]) == 1
    _refusal(capsys.readouterr().err, weights, QUERY_WEIGHT)
    assert not list_checkpoints(out / CHECKPOINTS_DIR)
