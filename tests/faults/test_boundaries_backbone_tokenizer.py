"""A tokenizer that does not fit the weights a model starts from is refused, through every entry point
that builds a model from them, naming the config.json that fixes the vocabulary and both values:

  train stage 1   `backbone_dir`: the backbone's config.json (the real PaliGemma2 pads 257,153 tokens
                  to 257,216 embedding rows, so a shorter tokenizer is fine, a longer one is not)
  train stage 2   `init_from`: the previous stage's checkpoint config.json
  eval, predict   the checkpoint's config.json

Each mismatch is one of: the tokenizer longer than the embedding, or another pad / bos / eos /
<image> id. The tokenizer is always the micro world's prepared one; the weights are made not to fit it.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from occvla.cli import main
from occvla.data.tokenizer import load_tokenizer
from occvla.eval.trained_model import save_inference_checkpoint
from occvla.models.backbone import build_backbone
from occvla.models.checkpoint import CHECKPOINTS_DIR, list_checkpoints
from occvla.models.config import BackboneConfig
from occvla.models.occvla import OccVLA
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.train.architecture import resolve_model_config
from occvla.train.config import TrainConfig

from .boundaries_world import micro_prepared


def _tokenizer():
    return load_tokenizer(micro_prepared() / "train" / "tokenizer")


def _fitting_backbone() -> BackboneConfig:
    return preset("tiny").with_tokenizer(_tokenizer()).backbone


# name -> (the backbone field made not to fit, its value, the words of the refusal), the tokenizer's
# own values read from the tokenizer, so the expected message carries both sides.
def _mismatches() -> dict[str, tuple[str, int, str]]:
    tok = _tokenizer()
    fitting = _fitting_backbone()
    shorter = len(tok) - 1
    # A fresh id (below the shorter vocabulary) that none of the tokenizer's special tokens has.
    taken = {tok.pad_token_id, tok.bos_token_id, tok.eos_token_id, fitting.image_token_id}
    other = next(i for i in range(10, shorter) if i not in taken)
    return {
        "longer": ("vocab_size", shorter,
                   f"tokenizer has {len(tok)} entries but the model's vocab_size is {shorter}"),
        "pad": ("pad_token_id", other, f"pad_token_id: tokenizer {tok.pad_token_id} != model {other}"),
        "bos": ("bos_token_id", other, f"bos_token_id: tokenizer {tok.bos_token_id} != model {other}"),
        "eos": ("eos_token_id", other, f"eos_token_id: tokenizer {tok.eos_token_id} != model {other}"),
        "image": ("image_token_id", other, f"image_token_id: tokenizer {fitting.image_token_id} != model {other}"),
    }


CASES = ("longer", "pad", "bos", "eos", "image")


def _unfit_backbone(case: str) -> BackboneConfig:
    field, value, _ = _mismatches()[case]
    fitting = _fitting_backbone()
    if field == "vocab_size" and fitting.image_token_id >= value:
        # The tiny tokenizer's <image> is its last entry: keep it inside the shorter embedding.
        return replace(fitting, vocab_size=value, image_token_id=value - 1)
    return replace(fitting, **{field: value})


def _message(case: str) -> str:
    message = _mismatches()[case][2]
    if case == "longer" and _unfit_backbone(case).image_token_id != _fitting_backbone().image_token_id:
        message += "; image_token_id"  # both problems are listed, the length first
    return message


@pytest.fixture(scope="module", params=CASES)
def unfit(request, tmp_path_factory) -> dict:
    """A backbone directory and an OccVLA run whose weights do not fit the prepared tokenizer."""
    case = request.param
    root = tmp_path_factory.mktemp(f"unfit_{case}")
    backbone = _unfit_backbone(case)
    torch.manual_seed(0)
    build_backbone(backbone).save_pretrained(root / "backbone")
    model = OccVLA(replace(preset("tiny"), backbone=backbone))
    save_inference_checkpoint(model, root / "run", "tiny")  # no tokenizer beside it: the split's is used
    (_, checkpoint), = list_checkpoints(root / "run" / CHECKPOINTS_DIR)
    return {"case": case, "backbone": root / "backbone", "run": root / "run", "checkpoint": checkpoint,
            "message": _message(case)}


def _refusal(err: str, config_json: Path, message: str) -> None:
    line = next((line for line in err.splitlines() if "the tokenizer does not fit the model" in line), None)
    assert line is not None, err
    assert f"{config_json}: the tokenizer does not fit the model: " in line and message in line, line


def test_resolve_model_config_from_backbone_dir_refuses_an_unfit_tokenizer(unfit):
    config = TrainConfig(stage=Stage.DRIVING_FINETUNE, model_preset="tiny", backbone_dir=str(unfit["backbone"]))
    with pytest.raises(ValueError) as caught:
        resolve_model_config(config, _tokenizer())
    _refusal(str(caught.value), unfit["backbone"] / "config.json", unfit["message"])


def test_resolve_model_config_from_backbone_dir_takes_a_fitting_tokenizer(tmp_path):
    # The control: the same path with the tokenizer's own vocabulary, and with a padded one (as the real
    # PaliGemma2's 257,216 rows for 257,153 tokens), is accepted and keeps the checkpoint's rows.
    tok = _tokenizer()
    for name, backbone in (("same", _fitting_backbone()), ("padded", replace(_fitting_backbone(),
                                                                            vocab_size=len(tok) + 64))):
        build_backbone(backbone).save_pretrained(tmp_path / name)
        config = TrainConfig(stage=Stage.DRIVING_FINETUNE, model_preset="tiny", backbone_dir=str(tmp_path / name))
        assert resolve_model_config(config, tok).backbone.vocab_size == backbone.vocab_size


def _train(tmp_path: Path, stage: str, **start: Path) -> int:
    sets = [arg for name, path in start.items() for arg in ("--set", f"{name}={path}")]
    return main(["train", "--config", "tiny", "--stage", stage, "--data", str(micro_prepared()),
                 "--out", str(tmp_path / "out"), "--no-progress", "--set", "max_steps=1", *sets])


def test_train_stage_1_from_backbone_dir_refuses_an_unfit_tokenizer(unfit, tmp_path, capsys):
    assert _train(tmp_path, "1", backbone_dir=unfit["backbone"]) == 1
    _refusal(capsys.readouterr().err, unfit["backbone"] / "config.json", unfit["message"])
    assert not list_checkpoints(tmp_path / "out" / CHECKPOINTS_DIR)


def test_train_from_init_from_refuses_an_unfit_tokenizer(unfit, tmp_path, capsys):
    assert _train(tmp_path, "2", init_from=unfit["run"]) == 1
    _refusal(capsys.readouterr().err, unfit["checkpoint"] / "config.json", unfit["message"])
    assert not list_checkpoints(tmp_path / "out" / CHECKPOINTS_DIR)


def test_train_from_init_from_and_backbone_dir_checks_the_tokenizer_against_both(unfit, tmp_path, capsys):
    # init_from's weights fit the tokenizer, the backbone's do not: the backbone is still read, so refused.
    run = tmp_path / "fitting_run"
    save_inference_checkpoint(OccVLA(replace(preset("tiny"), backbone=_fitting_backbone())), run, "tiny")
    assert _train(tmp_path, "2", init_from=run, backbone_dir=unfit["backbone"]) == 1
    _refusal(capsys.readouterr().err, unfit["backbone"] / "config.json", unfit["message"])


def test_eval_refuses_an_unfit_tokenizer(unfit, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "--split", str(micro_prepared() / "val"), "--checkpoint", str(unfit["run"]),
                 "--out", str(out), "--no-progress"]) == 2
    _refusal(capsys.readouterr().err, unfit["checkpoint"] / "config.json", unfit["message"])
    assert not out.exists()


def test_predict_refuses_an_unfit_tokenizer(unfit, tmp_path, capsys):
    out = tmp_path / "predict"
    assert main(["predict", "--checkpoint", str(unfit["run"]), "--split", str(micro_prepared() / "val"),
                 "--frame", "0", "--out", str(out)]) == 2
    _refusal(capsys.readouterr().err, unfit["checkpoint"] / "config.json", unfit["message"])
    assert not out.exists()
