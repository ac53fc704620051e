"""A backbone directory (`backbone_dir`, a Hugging Face PaliGemma2 folder) whose files transformers or
safetensors cannot read is refused in one line naming the file and what is wrong, as the project's own
checkpoint reader does (occvla.models.checkpoint), never by the third-party reader's raw error
(`SafetensorError: header too large`, transformers' `RuntimeError` about `ignore_mismatched_sizes`,
a JSONDecodeError, an AttributeError...), which names neither.

The faults are planted in copies of a small sharded `save_pretrained` backbone; the vocabulary case is
the issue's own, on the real-shaped PaliGemma2 directory (257,216 embedding rows, config.json edited to
257,300)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from occvla.cli import main
from occvla.data.tokenizer import load_tokenizer
from occvla.models.backbone import (
    HF_CONFIG_FILE,
    HF_INDEX_FILE,
    build_backbone,
    load_backbone,
    read_backbone_config,
)
from occvla.models.checkpoint import CHECKPOINTS_DIR, CheckpointError, CheckpointKeyError, list_checkpoints
from occvla.models.config_io import ModelConfigError
from occvla.models.presets import preset

from ..rehearsal.paligemma_fixture import write_config, write_weights
from .boundaries_world import micro_prepared

SHARD_BYTES = "200KB"  # the tiny backbone in several shards, so an index names them


@pytest.fixture(scope="module")
def good_backbone(tmp_path_factory) -> Path:
    """A tiny PaliGemma2 that fits the micro world's tokenizer, saved in shards with an index. Read-only."""
    config = preset("tiny").with_tokenizer(load_tokenizer(micro_prepared() / "train" / "tokenizer"))
    directory = tmp_path_factory.mktemp("backbone") / "paligemma_tiny"
    torch.manual_seed(0)
    build_backbone(config.backbone).save_pretrained(directory, max_shard_size=SHARD_BYTES)
    assert len(_shards(directory)) > 2 and (directory / HF_INDEX_FILE).is_file()
    return directory


def _shards(directory: Path) -> list[Path]:
    return sorted(directory.glob("model-*.safetensors"))


def _planted(good: Path, tmp_path: Path, plant: Callable[[Path], object]) -> Path:
    bad = tmp_path / "planted"
    shutil.copytree(good, bad)
    plant(bad)
    return bad


def _load(directory: Path):
    return load_backbone(read_backbone_config(directory), directory)


def _one_line(exc: BaseException) -> str:
    message = str(exc)
    assert "\n" not in message, message
    return message


def _corrupt_header(d: Path) -> None:
    shard = _shards(d)[0]
    data = bytearray(shard.read_bytes())
    data[:8] = (1 << 40).to_bytes(8, "little")  # the header length: a terabyte
    shard.write_bytes(bytes(data))


def _truncated(d: Path) -> None:
    shard = _shards(d)[-1]
    shard.write_bytes(shard.read_bytes()[:-100])


def _emptied(d: Path) -> None:
    _shards(d)[0].write_bytes(b"")


def _shard_removed(d: Path) -> None:
    _shards(d)[-1].unlink()


def _index_not_json(d: Path) -> None:
    (d / HF_INDEX_FILE).write_text('{"weight_map": ')


def _index_without_weight_map(d: Path) -> None:
    (d / HF_INDEX_FILE).write_text(json.dumps({"metadata": {}}))


def _index_maps_an_absent_tensor(d: Path) -> None:
    index = json.loads((d / HF_INDEX_FILE).read_text())
    index["weight_map"]["model.language_model.layers.0.mlp.gate_proj.extra"] = _shards(d)[0].name
    (d / HF_INDEX_FILE).write_text(json.dumps(index))


def _no_weights(d: Path) -> None:
    for file in d.glob("model*.safetensors*"):
        file.unlink()


@pytest.mark.parametrize(("plant", "file", "words"), [
    (_corrupt_header, lambda d: _shards(d)[0],
     "not a readable safetensors file (Error while deserializing header: header too large)"),
    (_truncated, lambda d: _shards(d)[-1], "not a readable safetensors file (Error while deserializing header: "),
    (_emptied, lambda d: _shards(d)[0], "not a readable safetensors file (Error while deserializing header: "),
    (_shard_removed, lambda d: d / HF_INDEX_FILE, "names shard(s) missing from"),
    (_index_not_json, lambda d: d / HF_INDEX_FILE, "not valid JSON"),
    (_index_without_weight_map, lambda d: d / HF_INDEX_FILE, "field 'weight_map' must map each tensor name"),
    (_index_maps_an_absent_tensor, lambda d: d / HF_INDEX_FILE,
     "that it does not hold: model.language_model.layers.0.mlp.gate_proj.extra"),
    (_no_weights, lambda d: d, "holds no safetensors weights (neither model.safetensors nor "
                               "model.safetensors.index.json)"),
], ids=lambda v: v.__name__.strip("_") if callable(v) and v.__name__ != "<lambda>" else None)
def test_unreadable_weight_files_are_refused_naming_the_file(good_backbone, tmp_path, plant, file, words):
    bad = _planted(good_backbone, tmp_path, plant)
    with pytest.raises(CheckpointError) as caught:
        _load(bad)
    message = _one_line(caught.value)
    assert message.startswith(str(file(bad))) and words in message, message
    if plant is _shard_removed:
        assert _shards(good_backbone)[-1].name in message


def _config_edit(edit: Callable[[dict], object]) -> Callable[[Path], None]:
    def plant(d: Path) -> None:
        data = json.loads((d / HF_CONFIG_FILE).read_text())
        edit(data)
        (d / HF_CONFIG_FILE).write_text(json.dumps(data))
    plant.__name__ = edit.__name__
    return plant


def _not_json(d: Path) -> None:
    (d / HF_CONFIG_FILE).write_text("{not json")


def _a_list(d: Path) -> None:
    (d / HF_CONFIG_FILE).write_text("[1, 2]")


def _bert(data: dict) -> None:
    data["model_type"] = "bert"


def _no_text_config(data: dict) -> None:
    data["text_config"] = "gemma2"


def _image_id_outside_the_vocabulary(data: dict) -> None:
    data["image_token_index"] = 10**6


@pytest.mark.parametrize(("plant", "words"), [
    (_not_json, "not valid JSON"),
    (_a_list, "must be a JSON object, it holds a list"),
    (_config_edit(_bert), "model_type must be 'paligemma' (a PaliGemma2 checkpoint), got 'bert'"),
    (_config_edit(_no_text_config), "not a usable PaliGemma2 config"),
    (_config_edit(_image_id_outside_the_vocabulary), "BackboneConfig.image_token_id must be an int in"),
], ids=lambda v: v.__name__.strip("_") if callable(v) else None)
def test_an_unreadable_config_json_is_refused_naming_it(good_backbone, tmp_path, plant, words):
    bad = _planted(good_backbone, tmp_path, plant)
    with pytest.raises(ModelConfigError) as caught:
        _load(bad)
    message = _one_line(caught.value)
    assert message.startswith(f"{bad / HF_CONFIG_FILE}: ") and words in message, message


def test_a_tensor_of_another_shape_is_refused_naming_it_and_both_shapes(good_backbone, tmp_path):
    def widen_the_projector_bias(d: Path) -> None:
        for shard in _shards(d):
            state = load_file(shard)
            (key,) = [k for k in state if k.endswith("multi_modal_projector.linear.bias")] or [None]
            if key is not None:
                state[key] = torch.zeros(state[key].shape[0] + 1)
                save_file(state, shard, metadata={"format": "pt"})
                return
        raise AssertionError("no projector bias")

    bad = _planted(good_backbone, tmp_path, widen_the_projector_bias)
    width = read_backbone_config(bad).text_hidden_size
    with pytest.raises(CheckpointKeyError) as caught:
        _load(bad)
    message = _one_line(caught.value)
    assert f"checkpoint {bad} does not match PaliGemma2: mismatched keys: " in message
    assert f"multi_modal_projector.linear.bias ({width + 1},) != ({width},)" in message, message


@pytest.fixture(scope="module")
def real_shaped_weights(tmp_path_factory) -> Path:
    """The real-shaped google/paligemma2-3b-pt-224 config and bf16 shards (no tokenizer). Read-only."""
    directory = tmp_path_factory.mktemp("real_shaped") / "paligemma2-3b-pt-224"
    directory.mkdir()
    write_config(directory)
    write_weights(directory)
    return directory


def test_a_config_vocab_size_that_disagrees_with_the_embedding_rows_is_refused_naming_both(real_shaped_weights,
                                                                                             tmp_path):
    # The case: config.json says 257,300, the embedding holds the real 257,216 rows.
    def vocab_257300(data: dict) -> None:
        data["text_config"]["vocab_size"] = 257_300

    bad = _planted(real_shaped_weights, tmp_path, _config_edit(vocab_257300))
    config = read_backbone_config(bad)
    assert config.vocab_size == 257_300
    with pytest.raises(CheckpointError) as caught:
        load_backbone(config, bad)
    message = _one_line(caught.value)
    assert message == (f"{bad / HF_CONFIG_FILE}: vocab_size 257300 does not match the token embedding's 257216 "
                       "rows (model-00001-of-00002.safetensors: language_model.model.embed_tokens.weight)")


def test_stage_1_from_a_corrupt_backbone_exits_with_one_line_naming_the_shard(good_backbone, tmp_path, capsys):
    bad = _planted(good_backbone, tmp_path, _corrupt_header)
    out = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--stage", "1", "--data", str(micro_prepared()), "--out", str(out),
                 "--no-progress", "--set", "max_steps=1", "--set", f"backbone_dir={bad}"]) == 1
    err = capsys.readouterr().err
    assert (f"occvla train: error: {_shards(bad)[0]}: not a readable safetensors file (Error while deserializing "
            "header: header too large)") in err.splitlines(), err
    assert "Traceback" not in err and not list_checkpoints(out / CHECKPOINTS_DIR)
