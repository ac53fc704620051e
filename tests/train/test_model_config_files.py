"""Self-describing checkpoints: every checkpoint's config.json is the architecture its weights belong
to, read back exactly and strictly; tokenizers are checked against a fixed vocabulary."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from occvla.models.checkpoint import checkpoint_model_config
from occvla.models.config import BackboneConfig
from occvla.models.config_io import (
    MODEL_CONFIG_FILE,
    ModelConfigError,
    config_from_dict,
    config_to_dict,
    config_to_json,
    read_model_config,
)
from occvla.models.presets import ModelPreset, preset
from occvla.models.stage import Stage
from occvla.train.architecture import resolve_vqvae_config
from occvla.train.config import TrainConfig


@pytest.mark.parametrize("name", [p.value for p in ModelPreset])
def test_every_preset_round_trips_through_json_exactly(name):
    config = preset(name)
    back = config_from_dict(json.loads(config_to_json(config)), "x")
    assert back == config
    assert back.vqvae == config.vqvae and config_from_dict(config_to_dict(config.vqvae), "v") == config.vqvae


SHIPPED_MODEL_FILES = sorted((Path(__file__).resolve().parents[2] / "configs").rglob("*_model.json"))


@pytest.mark.parametrize("path", SHIPPED_MODEL_FILES, ids=[p.name for p in SHIPPED_MODEL_FILES])
def test_every_shipped_model_config_file_reads_under_the_current_fields(path):
    # configs/pretrain/tiny_vlm_model.json once fell behind a planning-head change and refused to load.
    config = read_model_config(path)
    assert config_from_dict(config_to_dict(config), str(path)) == config


def test_the_pretraining_model_file_is_the_tiny_preset_as_a_plain_paligemma2():
    config = read_model_config(Path(__file__).resolve().parents[2] / "configs" / "pretrain" / "tiny_vlm_model.json")
    plain = replace(preset("tiny"), adapters=config.adapters)
    assert config.adapters.kind.value == "none"
    assert replace(config, backbone=plain.backbone) == plain  # the vocabulary is the base's own


def _written(tmp_path, data) -> object:
    path = tmp_path / MODEL_CONFIG_FILE
    path.write_text(json.dumps(data))
    return path


def test_bad_model_config_files_name_the_file_and_field(tmp_path):
    good = config_to_dict(preset("tiny"))
    unknown = {**good, "backbone": {**good["backbone"], "text_widht": 3}}
    with pytest.raises(ModelConfigError, match=r"config\.json\.backbone: BackboneConfig has unknown field\(s\) \['text_widht'\]"):
        read_model_config(_written(tmp_path, unknown))
    missing = {k: v for k, v in good.items() if k != "occ_loss_weight"}
    with pytest.raises(ModelConfigError, match=r"missing field\(s\) \['occ_loss_weight'\]"):
        read_model_config(_written(tmp_path, missing))
    bad_enum = {**good, "adapters": {**good["adapters"], "kind": "houlsby"}}
    with pytest.raises(ModelConfigError, match=r"config\.json\.adapters: AdapterConfig\.kind must be one of 'none', 'bottleneck', 'lora', got 'houlsby'"):
        read_model_config(_written(tmp_path, bad_enum))
    bad_value = {**good, "backbone": {**good["backbone"], "text_num_layers": -1}}
    with pytest.raises(ModelConfigError, match=r"config\.json\.backbone: BackboneConfig\.text_num_layers must be a positive int"):
        read_model_config(_written(tmp_path, bad_value))
    with pytest.raises(ModelConfigError, match="model_type must be one of occvla, scene_vqvae, got 'bert'"):
        read_model_config(_written(tmp_path, {**good, "model_type": "bert"}))
    (tmp_path / MODEL_CONFIG_FILE).write_text("{not json")
    with pytest.raises(ModelConfigError, match="not valid JSON"):
        read_model_config(tmp_path / MODEL_CONFIG_FILE)


def test_an_old_checkpoint_without_config_json_is_refused_not_guessed(tmp_path):
    with pytest.raises(ModelConfigError, match="written before checkpoints recorded their model config"):
        checkpoint_model_config(tmp_path)


class _Tok:
    """The TokenizerLike surface of a PaliGemma2 tokenizer, without its 257k-entry vocabulary."""

    def __init__(self, length: int, pad=0, bos=2, eos=1, image=257152):
        self.length, self.pad_token_id, self.bos_token_id, self.eos_token_id, self.image = length, pad, bos, eos, image

    def __len__(self) -> int:
        return self.length

    def convert_tokens_to_ids(self, token: str) -> int:
        assert token == "<image>"
        return self.image


def test_a_tokenizer_fits_a_padded_checkpoint_vocabulary_when_shorter_with_the_same_special_ids():
    paper = BackboneConfig()  # the real checkpoint: 257,216 embedding rows, <image> 257,152
    paper.check_tokenizer(_Tok(257_153), "ckpt")  # the real tokenizer: 257,153 entries
    with pytest.raises(ValueError, match="ckpt: .*tokenizer has 257300 entries but the model's vocab_size is 257216"):
        paper.check_tokenizer(_Tok(257_300), "ckpt")
    with pytest.raises(ValueError, match="pad_token_id: tokenizer 5 != model 0; image_token_id: tokenizer 7 != model 257152"):
        paper.check_tokenizer(_Tok(257_153, pad=5, image=7), "ckpt")
    # Random init sizes the vocabulary to the tokenizer; a checkpoint's vocabulary is taken as it is.
    assert paper.with_tokenizer(_Tok(257_153)).vocab_size == 257_153
    tiny = preset("tiny").backbone
    assert tiny.with_vocabulary_of(paper).vocab_size == 257_216
    assert tiny.with_vocabulary_of(paper).text_hidden_size == tiny.text_hidden_size


def test_a_vqvae_stage_takes_its_architecture_from_a_model_config_file(tmp_path):
    narrow = replace(preset("paligemma2-3b-224"), vqvae=replace(preset("paligemma2-3b-224").vqvae, base_channels=8,
                                                                 norm_groups=4))
    path = tmp_path / "model.json"
    path.write_text(config_to_json(narrow))
    config = TrainConfig(stage=Stage.VQVAE, model_preset="paligemma2-3b-224", model_config=str(path))
    assert resolve_vqvae_config(config) == narrow.vqvae
    assert resolve_vqvae_config(replace(config, model_config=None)) == preset("paligemma2-3b-224").vqvae
    with pytest.raises(ValueError, match="model_config and init_from are exclusive"):
        TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, model_config=str(path), init_from=str(tmp_path))


def test_resume_refuses_a_checkpoint_holding_another_architecture(tmp_path):
    from occvla.models.checkpoint import CheckpointError
    from occvla.train.resume import check_same_architecture

    (tmp_path / MODEL_CONFIG_FILE).write_text(config_to_json(preset("tiny")))
    check_same_architecture(tmp_path, preset("tiny"))
    wider = replace(preset("tiny"), occ_loss_weight=0.5, max_new_tokens=7)
    with pytest.raises(CheckpointError, match=r"another model than the checkpoint holds \(differing: max_new_tokens, occ_loss_weight\)"):
        check_same_architecture(tmp_path, wider)


def test_eval_and_predict_refuse_a_checkpoint_from_before_config_json_naming_it(tmp_path, capsys):
    """A checkpoint whose manifest lists no config.json (written by an older occvla) is refused with a
    message; its model is never rebuilt from today's preset of the same name."""
    from occvla.cli import main
    from occvla.data.tokenizer import build_tiny_tokenizer
    from occvla.eval.trained_model import save_inference_checkpoint
    from occvla.models.occvla import OccVLA

    tokenizer = build_tiny_tokenizer(["a scene", "go straight"], vocab_size=300)
    run = tmp_path / "old_run"
    checkpoint = save_inference_checkpoint(OccVLA(preset("tiny").with_tokenizer(tokenizer)), run, "tiny")
    tokenizer.save_pretrained(str(run / "tokenizer"))
    manifest = json.loads((checkpoint / "manifest.json").read_text())
    del manifest["files"][MODEL_CONFIG_FILE]
    (checkpoint / "manifest.json").write_text(json.dumps(manifest))
    (checkpoint / MODEL_CONFIG_FILE).unlink()
    assert main(["predict", "--checkpoint", str(run), "--images", *["x.jpg"] * 6, "--ego-state", "e.json"]) == 2
    err = capsys.readouterr().err
    assert f"{checkpoint / MODEL_CONFIG_FILE} is missing" in err and "written before checkpoints recorded" in err
