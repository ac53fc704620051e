"""The view-token variants of `tiny` (benchmarks/view_size_curve.py): they build, their vision tower
turns a view of their size into the stated token count, and everything else is tiny's."""

from dataclasses import replace

import pytest
import torch

from occvla.models.backbone import build_backbone
from occvla.models.presets import ModelPreset, preset, tiny


@pytest.mark.parametrize(("name", "image_size", "patch_size"), [("tiny-224", 224, 16), ("tiny-p8", 112, 8)])
def test_view_variants_differ_from_tiny_only_in_their_view_tokens(name, image_size, patch_size):
    config = preset(ModelPreset(name))
    b = config.backbone
    assert (b.image_size, b.patch_size) == (image_size, patch_size)
    assert b.tokens_per_view == 196 and b.num_image_tokens == 6 * 196
    # the whole image block fits the local window and the context, with room for a chain of thought
    assert b.num_image_tokens < b.sliding_window and b.max_sequence_length - b.num_image_tokens >= 512
    same_backbone = replace(b, image_size=112, patch_size=16, sliding_window=tiny().backbone.sliding_window,
                            max_position_embeddings=tiny().backbone.max_position_embeddings)
    assert replace(config, backbone=same_backbone) == tiny()


@pytest.mark.parametrize("name", ["tiny", "tiny-224", "tiny-p8"])
def test_the_vision_tower_gives_the_stated_tokens_per_view(name):
    b = preset(name).backbone
    tower = build_backbone(b).model.vision_tower
    with torch.no_grad():
        out = tower(torch.zeros(1, 3, b.image_size, b.image_size)).last_hidden_state
    assert out.shape == (1, b.tokens_per_view, b.vision_hidden_size)
    assert b.tokens_per_view == (49 if name == "tiny" else 196)


def test_tiny_is_unchanged():
    b = tiny().backbone
    assert (b.image_size, b.patch_size, b.tokens_per_view, b.sliding_window, b.max_position_embeddings) == (
        112, 16, 49, 512, 1024)
