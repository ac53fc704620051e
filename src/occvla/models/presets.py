"""The three model sizes: `tiny` (CPU tests, demo), `small` (CPU benchmark), `paligemma2-3b-224` (paper),
and two variants of `tiny`'s view tokens (`tiny-224`, `tiny-p8`) that benchmarks/view_size_curve.py compares.

Plain functions; `ModelPreset` names them (the only spelling of a preset's name) and `preset` builds one.
"""

from __future__ import annotations

import enum
from dataclasses import replace

from occvla.models.config import BackboneConfig, OccVLAConfig
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.planning_head_config import PlanningHeadConfig
from occvla.models.vqvae_config import VQVAEConfig

# Tiny vocabularies (occvla.data.tokenizer) put <pad> <eos> <bos> <unk> <image> first; a tokenizer overrides
# these with `OccVLAConfig.with_tokenizer`.
TINY_VOCAB_SIZE = 2048
TINY_SPECIAL_IDS = {"pad_token_id": 0, "eos_token_id": 1, "bos_token_id": 2, "image_token_id": 4}
# Generation budget of the tiny-vocabulary presets: the synthetic world's CoT targets run to ~95 tiny-BPE
# tokens (scene line, history, reasoning, meta action), and the meta action is the LAST line, so a
# budget below that (it was 48) cut every CoT before "Meta action:" and nothing could ever parse.
TINY_MAX_NEW_TOKENS = 128


def tiny() -> OccVLAConfig:
    """Text 256 x 4 layers, SigLIP 128 x 2 layers, patch 16, 112-px views (294 image tokens);
    occupancy 100 x 100 x 8 at 0.8 m -> 25 x 25 latent filled by 5 x 5 queries of 5 x 5 cells."""
    backbone = BackboneConfig(
        vocab_size=TINY_VOCAB_SIZE,
        **TINY_SPECIAL_IDS,
        text_hidden_size=256,
        text_intermediate_size=1024,
        text_num_layers=4,
        text_num_heads=4,
        text_num_kv_heads=2,
        text_head_dim=64,
        query_pre_attn_scalar=64,
        sliding_window=512,
        max_position_embeddings=1024,
        vision_hidden_size=128,
        vision_intermediate_size=512,
        vision_num_layers=2,
        vision_num_heads=2,
        patch_size=16,
        image_size=112,
    )
    vqvae = VQVAEConfig.tiny()
    return OccVLAConfig(
        backbone=backbone,
        vqvae=vqvae,
        occ_head=OccupancyHeadConfig.for_vqvae(vqvae, hidden_size=backbone.text_hidden_size, patch_size=5),
        planning=PlanningHeadConfig(visual_dim=backbone.text_hidden_size, hidden_dim=128),
        train_vision_tower=True,  # random-initialised: nothing pretrained to keep frozen
        train_text_base=True,
        max_new_tokens=TINY_MAX_NEW_TOKENS,
    )


# The view-token variants: 14 x 14 = 196 tokens per view (1,176 image tokens for 6 views) instead of
# tiny's 7 x 7 = 49, so the context and the local window grow past the image block (both must exceed it).
_VIEW_VARIANT_CONTEXT = 2048


def _tiny_view_variant(image_size: int, patch_size: int) -> OccVLAConfig:
    config = tiny()
    backbone = replace(config.backbone, image_size=image_size, patch_size=patch_size,
                       sliding_window=_VIEW_VARIANT_CONTEXT, max_position_embeddings=_VIEW_VARIANT_CONTEXT)
    return replace(config, backbone=backbone)


def tiny_224() -> OccVLAConfig:
    """`tiny` on 224-px views, patch 16: 196 tokens per view (1,176 image tokens)."""
    return _tiny_view_variant(image_size=224, patch_size=16)


def tiny_p8() -> OccVLAConfig:
    """`tiny` on its 112-px views with 8-px patches: 196 tokens per view (1,176 image tokens)."""
    return _tiny_view_variant(image_size=112, patch_size=8)


def small() -> OccVLAConfig:
    """A few times `tiny`: text 512 x 6 layers, SigLIP 256 x 4 layers, 160-px views (600 image tokens),
    625 occupancy queries over the 25 x 25 latent of the 0.8 m grid."""
    backbone = BackboneConfig(
        vocab_size=TINY_VOCAB_SIZE,
        **TINY_SPECIAL_IDS,
        text_hidden_size=512,
        text_intermediate_size=2048,
        text_num_layers=6,
        text_num_heads=8,
        text_num_kv_heads=4,
        text_head_dim=64,
        query_pre_attn_scalar=64,
        sliding_window=1024,
        max_position_embeddings=2048,
        vision_hidden_size=256,
        vision_intermediate_size=1024,
        vision_num_layers=4,
        vision_num_heads=4,
        patch_size=16,
        image_size=160,
    )
    vqvae = VQVAEConfig.tiny()
    return OccVLAConfig(
        backbone=backbone,
        vqvae=vqvae,
        occ_head=OccupancyHeadConfig.for_vqvae(vqvae, hidden_size=backbone.text_hidden_size, patch_size=1),
        planning=PlanningHeadConfig(visual_dim=backbone.text_hidden_size),
        train_vision_tower=True,  # random-initialised: nothing pretrained to keep frozen
        train_text_base=True,
        max_new_tokens=TINY_MAX_NEW_TOKENS,
    )


def paligemma2_3b_224() -> OccVLAConfig:
    """The paper's backbone (BackboneConfig defaults = PaliGemma2-3B-224: 3,032,242,416 parameters);
    Occ3D grid 200 x 200 x 16 -> 50 x 50 x 128 latent, 25 x 25 = 625 queries of 2 x 2 cells."""
    backbone = BackboneConfig()
    vqvae = VQVAEConfig.full()
    return OccVLAConfig(
        backbone=backbone,
        vqvae=vqvae,
        occ_head=OccupancyHeadConfig.for_vqvae(vqvae, hidden_size=backbone.text_hidden_size, patch_size=2),
        planning=PlanningHeadConfig(visual_dim=backbone.text_hidden_size),
        max_new_tokens=256,
    )


class ModelPreset(enum.StrEnum):
    """The presets by name. A StrEnum: `--config tiny`, a YAML's `model_preset: tiny` and a saved
    trainer.json's "tiny" compare equal to (and format as) their member."""

    TINY = "tiny"
    SMALL = "small"
    PALIGEMMA2_3B_224 = "paligemma2-3b-224"
    TINY_224 = "tiny-224"
    TINY_P8 = "tiny-p8"

    @classmethod
    def parse(cls, name: str) -> ModelPreset:
        try:
            return cls(name)
        except ValueError:
            raise ValueError(f"unknown model preset {name!r}; allowed: {', '.join(cls)}") from None


def preset(name: ModelPreset | str) -> OccVLAConfig:
    """The model config of a preset (a member, or its name as the CLI spells it)."""
    member = ModelPreset.parse(name)
    if member is ModelPreset.TINY:
        return tiny()
    if member is ModelPreset.SMALL:
        return small()
    if member is ModelPreset.TINY_224:
        return tiny_224()
    if member is ModelPreset.TINY_P8:
        return tiny_p8()
    return paligemma2_3b_224()
