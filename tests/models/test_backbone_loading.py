"""Backbone build/load: the 3B preset has PaliGemma2-3B's exact parameter count; a save_pretrained
backbone reloads into OccVLA with equal outputs; bad checkpoints are refused naming the bad keys."""

import dataclasses

import pytest
import torch
from safetensors.torch import load_file, save_file

from occvla.models.backbone import build_backbone, count_parameters
from occvla.models.checkpoint import (
    CheckpointKeyError,
    load_vqvae_decoder,
    load_weights_file,
    save_weights_file,
)
from occvla.models.occvla import OccVLA
from occvla.models.presets import paligemma2_3b_224, tiny
from occvla.models.vqvae import SceneVQVAE

from ..support.random_batch import random_driving_batch

PALIGEMMA2_3B_224_PARAMETERS = 3_032_242_416  # google/paligemma2-3b-pt-224, lm_head tied


def test_3b_preset_on_meta_has_the_stock_parameter_count_and_new_modules_are_separate():
    config = paligemma2_3b_224()
    with torch.device("meta"):
        model = OccVLA(config)
    counts = model.parameter_counts()
    backbone = counts.pop("backbone")
    new = counts
    print(f"\nbackbone {backbone:,}; new modules: " + ", ".join(f"{k} {v:,}" for k, v in new.items()))
    assert backbone == PALIGEMMA2_3B_224_PARAMETERS
    assert count_parameters(model.backbone) == backbone  # bottleneck adapters live outside the backbone
    assert count_parameters(model) == backbone + sum(new.values())
    assert new["occupancy queries"] == config.num_queries * config.backbone.text_hidden_size
    assert config.num_queries == 625 and config.backbone.num_image_tokens == 6 * 256


@pytest.fixture(scope="module")
def saved_backbone(tmp_path_factory):
    torch.manual_seed(0)
    config = tiny()
    stock = build_backbone(config.backbone).eval()
    directory = tmp_path_factory.mktemp("paligemma_tiny")
    stock.save_pretrained(directory)
    return config, stock, directory


def test_save_pretrained_backbone_reloads_into_occvla_with_equal_outputs(saved_backbone):
    config, stock, directory = saved_backbone
    model = OccVLA.from_backbone_dir(config, directory).eval()
    for key, value in stock.state_dict().items():
        assert torch.equal(model.backbone.state_dict()[key], value), key
    batch = random_driving_batch(config, batch_size=2)
    n_img = config.backbone.num_image_tokens
    with torch.no_grad():
        ours = model.joint_forward(batch.observation, batch.targets, with_occupancy=False).text_logits_BKV
        ref = stock(
            input_ids=batch.targets.input_ids_BL,
            pixel_values=batch.observation.images_BVCHW.flatten(0, 1),
            attention_mask=batch.targets.attention_mask_BL,
            token_type_ids=batch.targets.token_type_ids_BL,
        ).logits[:, n_img:]
    real = batch.targets.attention_mask_BL[:, n_img:].bool()
    assert torch.equal(ours[real], ref[real])


def _copy_checkpoint(src, dst, edit):
    dst.mkdir()
    (dst / "config.json").write_text((src / "config.json").read_text())
    state = load_file(src / "model.safetensors")
    edit(state)
    save_file(state, dst / "model.safetensors", metadata={"format": "pt"})
    return dst


def test_the_hub_key_layout_of_google_paligemma2_loads_unchanged(saved_backbone, tmp_path):
    # google/paligemma2-*-224 safetensors name SigLIP's weights `vision_tower.vision_model.*` and the
    # decoder `language_model.model.*`; transformers 5 maps both onto its module tree.
    config, stock, directory = saved_backbone

    def to_hub_layout(state):
        for key in [k for k in state if k.startswith("vision_tower.")]:
            state["vision_tower.vision_model." + key.removeprefix("vision_tower.")] = state.pop(key)
        assert any(k.startswith("language_model.model.layers.") for k in state)

    hub = _copy_checkpoint(directory, tmp_path / "hub", to_hub_layout)
    model = OccVLA.from_backbone_dir(config, hub)
    for key, value in stock.state_dict().items():
        assert torch.equal(model.backbone.state_dict()[key], value), key


def test_checkpoint_with_an_unexpected_key_is_refused_naming_it(saved_backbone, tmp_path):
    config, _, directory = saved_backbone
    bad_key = "model.language_model.layers.0.self_attn.extra_proj.weight"
    bad = _copy_checkpoint(directory, tmp_path / "bad", lambda s: s.__setitem__(bad_key, torch.zeros(2, 2)))
    with pytest.raises(CheckpointKeyError, match="extra_proj"):
        OccVLA.from_backbone_dir(config, bad)


def test_checkpoint_with_a_missing_key_is_refused_naming_it(saved_backbone, tmp_path):
    config, _, directory = saved_backbone

    # save_pretrained writes the stock hub layout (`language_model.model.layers...`); find the key by suffix.
    def drop(state):
        (gone,) = [k for k in state if k.endswith("layers.1.mlp.up_proj.weight")]
        state.pop(gone)

    bad = _copy_checkpoint(directory, tmp_path / "missing", drop)
    with pytest.raises(CheckpointKeyError, match=r"layers\.1\.mlp\.up_proj"):
        OccVLA.from_backbone_dir(config, bad)


def test_checkpoint_of_another_architecture_is_refused_naming_the_field(saved_backbone):
    config, _, directory = saved_backbone
    other = dataclasses.replace(config, backbone=dataclasses.replace(config.backbone, text_num_layers=3))
    with pytest.raises(ValueError, match="text_num_layers"):
        OccVLA.from_backbone_dir(other, directory)


def test_occvla_weights_round_trip_and_refuse_unknown_keys(tmp_path):
    config = tiny()
    torch.manual_seed(0)
    model = OccVLA(config)
    with torch.no_grad():
        model.stream.queries_QD.normal_()
    save_weights_file(model, tmp_path / "w.safetensors")
    assert not list(tmp_path.glob("*.tmp"))
    torch.manual_seed(1)
    fresh = OccVLA(config)
    load_weights_file(fresh, tmp_path / "w.safetensors")
    for (k, a), (_, b) in zip(model.state_dict().items(), fresh.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    state = load_file(tmp_path / "w.safetensors")
    state["stream.stray"] = torch.zeros(1)
    save_file(state, tmp_path / "bad.safetensors")
    with pytest.raises(CheckpointKeyError, match="stream.stray"):
        load_weights_file(fresh, tmp_path / "bad.safetensors")


def test_trained_vqvae_decoder_goes_into_the_occupancy_head():
    config = tiny()
    vqvae = SceneVQVAE(config.vqvae)
    model = OccVLA(config)
    load_vqvae_decoder(model.occ_head.decoder, vqvae.state_dict(), source="vqvae")
    for key, value in vqvae.decoder.state_dict().items():
        assert torch.equal(model.occ_head.decoder.state_dict()[key], value), key
    with pytest.raises(CheckpointKeyError, match="not a SceneVQVAE"):
        load_vqvae_decoder(model.occ_head.decoder, {"encoder.x": torch.zeros(1)}, source="wrong")
