"""Presets build valid, consistent configs; bad configs fail naming the field and what is allowed."""

import dataclasses

import pytest

from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.config import AdapterConfig, BackboneConfig, OccupancyStreamConfig, OccVLAConfig
from occvla.models.presets import ModelPreset, preset, tiny


@pytest.mark.parametrize("name", [p.value for p in ModelPreset])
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


def test_the_paper_preset_adapts_through_adapters_and_the_random_init_presets_train_everything():
    """Paper §3.4: PaliGemma2 is fine-tuned through adapters "to preserve the original vision-language
    modeling capabilities"; SigLIP and Gemma2 stay frozen in stages 1-2 (the 3B model, on the meta device)."""
    import torch

    from occvla.models.occvla import OccVLA
    from occvla.models.stage import Stage
    from occvla.models.trainable import ParamKind, configure_stage, param_kind

    with torch.device("meta"):
        paper = OccVLA(preset("paligemma2-3b-224"))
    stage1 = {param_kind(n) for n in configure_stage(paper, Stage.DRIVING_FINETUNE).trainable_names}
    stage2 = {param_kind(n) for n in configure_stage(paper, Stage.JOINT_OCC_LANGUAGE).trainable_names}
    assert stage1 == {ParamKind.ADAPTER}
    assert stage2 == {ParamKind.ADAPTER, ParamKind.QUERIES, ParamKind.OCC_PROJECTOR, ParamKind.OCC_DECODER}
    trained = sum(p.numel() for p in paper.parameters() if p.requires_grad)
    assert trained < 0.05 * sum(p.numel() for p in paper.parameters())  # not the ~415 M of SigLIP
    for name in ("tiny", "small"):
        assert preset(name).train_vision_tower and preset(name).train_text_base
