"""Presets build valid, consistent configs; bad configs fail naming the field and what is allowed."""

import dataclasses

import pytest

from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.config import AdapterConfig, BackboneConfig, OccupancyStreamConfig, OccVLAConfig
from occvla.models.presets import PRESETS, preset, tiny


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_is_consistent(name):
    config = preset(name)
    assert isinstance(config, OccVLAConfig)
    assert config.occ_head.latent_xy == config.vqvae.latent_xy
    assert config.backbone.num_image_tokens < config.backbone.sliding_window
    hf = config.backbone.to_hf_config()
    assert hf.text_config.num_image_tokens == config.backbone.tokens_per_view
    assert hf._attn_implementation == "eager"  # Gemma2 soft-capping: never SDPA
    assert BackboneConfig.from_hf_config(hf) == config.backbone


def test_tiny_and_paper_shapes():
    t = tiny()
    assert (t.backbone.text_hidden_size, t.backbone.text_num_layers) == (256, 4)
    assert (t.backbone.vision_hidden_size, t.backbone.vision_num_layers, t.backbone.patch_size) == (
        128,
        2,
        16,
    )
    assert t.backbone.image_size == 112 and t.grid_xyz == (100, 100, 8)
    big = preset("paligemma2-3b-224")
    assert big.grid_xyz == (200, 200, 16) and big.vqvae.latent_xy == (50, 50) and big.vqvae.latent_dim == 128
    assert big.backbone.num_image_tokens == 1536


def test_unknown_preset_and_bad_fields_are_named():
    with pytest.raises(ValueError, match="allowed: tiny, small, paligemma2-3b-224"):
        preset("huge")
    with pytest.raises(ValueError, match="text_num_kv_heads"):
        dataclasses.replace(tiny().backbone, text_num_kv_heads=3)
    with pytest.raises(ValueError, match="sliding_window"):
        dataclasses.replace(tiny().backbone, sliding_window=100)
    with pytest.raises(ValueError, match="image_token_id"):
        dataclasses.replace(tiny().backbone, image_token_id=10**6)
    with pytest.raises(ValueError, match="AdapterConfig.kind"):
        AdapterConfig(kind="bottleneck")
    with pytest.raises(ValueError, match="lora_target_modules"):
        AdapterConfig(lora_target_modules=("qkv",))
    with pytest.raises(ValueError, match="self_attention"):
        OccupancyStreamConfig(self_attention=1)
    with pytest.raises(ValueError, match="occ_head.hidden_size"):
        dataclasses.replace(tiny(), backbone=dataclasses.replace(tiny().backbone, text_hidden_size=128))


def test_with_tokenizer_takes_vocabulary_and_special_ids():
    tokenizer = build_tiny_tokenizer(["a small vocabulary"])
    config = tiny().with_tokenizer(tokenizer).backbone
    assert config.vocab_size == len(tokenizer)
    assert config.image_token_id == tokenizer.convert_tokens_to_ids("<image>")
    assert (config.pad_token_id, config.bos_token_id, config.eos_token_id) == (
        tokenizer.pad_token_id,
        tokenizer.bos_token_id,
        tokenizer.eos_token_id,
    )
