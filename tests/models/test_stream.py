"""The occupancy stream's cross-attention over cached image K/V equals the dense single-sequence joint
model (paper fig. 2 taken literally), for both settings of query self-attention; padding side and
rotary offsets do not change it; the joint attention mask matches a hand-written case."""

import dataclasses
import math

import pytest
import torch

from occvla.models.config import AttentionImpl
from occvla.models.occupancy_stream import OccupancyStream, bev_positional_encoding, image_kv_from_cache
from occvla.models.occvla import OccVLA, position_ids_from_mask
from occvla.models.presets import tiny

from ..support.attention_mask import joint_attention_mask
from ..support.joint_reference import dense_joint_forward
from ..support.random_batch import random_driving_batch


def test_joint_attention_mask_matches_the_hand_written_case():
    # One row [img, img, prompt, target, pad], types [0, 0, 0, 1, 1], 2 queries.
    attention = torch.tensor([[1, 1, 1, 1, 0]])
    types = torch.tensor([[0, 0, 0, 1, 1]])
    is_image = torch.tensor([[True, True, False, False, False]])
    expected = torch.tensor(
        [
            # img img prm tgt pad q0 q1
            [1, 1, 1, 0, 0, 0, 0],
            [1, 1, 1, 0, 0, 0, 0],
            [1, 1, 1, 0, 0, 0, 0],
            [1, 1, 1, 1, 0, 0, 0],
            [1, 1, 1, 1, 0, 0, 0],
            [1, 1, 0, 0, 0, 0, 0],
            [1, 1, 0, 0, 0, 0, 0],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(
        joint_attention_mask(attention, types, is_image, 2, queries_self_attend=False)[0], expected
    )
    with_self = expected.clone()
    with_self[5:, 5:] = True
    assert torch.equal(
        joint_attention_mask(attention, types, is_image, 2, queries_self_attend=True)[0], with_self
    )


# Gemma2's attention-logit cap of 50 never binds on a random tiny model (its logits are ~1), so a stream
# that dropped the soft-capping would still match; a cap of 1 binds, and then it would not. Likewise the
# presets' query_pre_attn_scalar equals head_dim, which would hide a head_dim ** -0.5 query scale.
BINDING_SOFTCAP = 1.0
QUERY_SCALAR_UNLIKE_HEAD_DIM = 16


@pytest.mark.parametrize(
    "self_attention, attn_softcap",
    [(False, None), (True, None), (False, BINDING_SOFTCAP)],
    ids=["cross-only", "with-self-attention", "gemma2-softcap-and-query-scale"],
)
def test_stream_from_cache_equals_the_dense_joint_sequence(self_attention, attn_softcap):
    config = tiny()
    config = dataclasses.replace(
        config, stream=dataclasses.replace(config.stream, self_attention=self_attention)
    )
    if attn_softcap is not None:
        config = dataclasses.replace(
            config,
            backbone=dataclasses.replace(
                config.backbone,
                attn_logit_softcapping=attn_softcap,
                query_pre_attn_scalar=QUERY_SCALAR_UNLIKE_HEAD_DIM,
            ),
        )
    torch.manual_seed(1)
    model = OccVLA(config).eval()
    with torch.no_grad():  # live adapters and queries, so nothing passes by being zero
        for p in model.adapters.parameters():
            p.normal_(std=0.05)
    batch = random_driving_batch(config, batch_size=2, seed=1)
    with torch.no_grad():
        ours = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
        dense = dense_joint_forward(
            model.backbone,
            model.stream,
            batch.targets.input_ids_BL,
            model._pixel_values(batch.observation),
            batch.targets.attention_mask_BL,
            batch.targets.token_type_ids_BL,
            position_ids_from_mask(batch.targets.attention_mask_BL),
        )
    torch.testing.assert_close(ours.query_hidden_BQD, dense.query_hidden_BQD, rtol=1e-5, atol=1e-5)
    n_img = config.backbone.num_image_tokens
    real = batch.targets.attention_mask_BL[:, n_img:].bool()
    torch.testing.assert_close(
        ours.text_logits_BKV[real], dense.text_logits_BLV[:, n_img:][real], rtol=1e-5, atol=1e-5
    )
    # The queries read the images: different pictures, different query states.
    other = dataclasses.replace(
        batch, observation=dataclasses.replace(batch.observation, images_BVCHW=batch.observation.images_BVCHW.flip(0))
    )
    with torch.no_grad():
        moved = model.joint_forward(other.observation, other.targets, with_occupancy=True).query_hidden_BQD
    assert not torch.allclose(moved, ours.query_hidden_BQD, atol=1e-3)


def test_left_and_right_padding_and_a_shifted_prompt_give_identical_occupancy():
    config = tiny()
    torch.manual_seed(2)
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=2, seed=2)
    with torch.no_grad():
        train_layout = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
        prompt_layout = model.prefill(batch.observation, with_occupancy=True)
    # Row 0 is left-padded in the prompt layout: its image block starts later, with the same positions.
    assert batch.observation.prompt_mask_BP[0, 0] == 0
    torch.testing.assert_close(
        prompt_layout.query_hidden_BQD, train_layout.query_hidden_BQD, rtol=1e-5, atol=1e-5
    )
    torch.testing.assert_close(
        prompt_layout.occ_logits_BCXYZ, train_layout.occ_logits_BCXYZ, rtol=1e-4, atol=1e-4
    )


def test_cache_that_lost_image_tokens_to_the_sliding_window_is_refused():
    config = tiny()
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=1)
    with torch.no_grad():
        cache = model.prefill(batch.observation).cache
    sliding = cache.layers[0]
    sliding.keys = sliding.keys[:, :, 1:]  # what a window shorter than the sequence leaves behind
    with pytest.raises(ValueError, match="sliding window"):
        image_kv_from_cache(cache, torch.zeros(1, dtype=torch.long), config.backbone.num_image_tokens)


def test_bev_encoding_matches_its_formula_on_a_hand_case():
    # Grid 2 x 3, width 8, temperature 100: cell centres normalised to (i + 0.5) / n * 2 pi along each
    # axis (the metric range cancels), frequencies 100 ** (k * 2 / 4) for k = 0, 1, i.e. 1 and 10.
    pe = bev_positional_encoding((2, 3), 8, 100.0)
    expected = []
    for ix in range(2):
        for iy in range(3):
            row = []
            for c in ((ix + 0.5) / 2 * 2 * math.pi, (iy + 0.5) / 3 * 2 * math.pi):
                row += [math.sin(c / 1), math.sin(c / 10), math.cos(c / 1), math.cos(c / 10)]
            expected.append(row)
    torch.testing.assert_close(pe, torch.tensor(expected), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="divisible by 4"):
        bev_positional_encoding((2, 3), 6, 100.0)


def test_a_non_square_query_grid_gets_one_query_per_cell_drawn_at_the_configured_scale():
    stream = OccupancyStream(tiny().stream, (2, 3), 16)
    assert stream.num_queries == 6 and stream.initial_states(2).shape == (2, 6, 16)
    torch.manual_seed(0)
    queries = OccupancyStream(tiny().stream, (32, 32), 64).queries_QD.detach()  # 65,536 draws
    std = tiny().stream.query_init_std
    assert abs(float(queries.mean())) < 0.05 * std and abs(float(queries.std()) / std - 1) < 0.02


def test_image_kv_for_another_number_of_layers_is_refused():
    config = tiny()
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=1)
    with torch.no_grad():
        cache = model.prefill(batch.observation).cache
        image_kv = image_kv_from_cache(cache, torch.zeros(1, dtype=torch.long), config.backbone.num_image_tokens)
        for wrong in (image_kv[:-1], [*image_kv, image_kv[-1]]):
            with pytest.raises(ValueError, match=f"image K/V for {len(wrong)} layers"):
                model.stream(model.language_model, wrong, torch.zeros(1, dtype=torch.long))


def test_bev_encoding_is_distinct_per_query_cell_and_row_major():
    pe = bev_positional_encoding((5, 4), 64, 10000.0)
    assert pe.shape == (20, 64)
    assert torch.cdist(pe, pe).add(torch.eye(20) * 1e3).min() > 1e-3
    # q = ix * qy + iy: the y half (second 32 channels) repeats every qy queries along x.
    torch.testing.assert_close(pe[0, 32:], pe[4, 32:])
    torch.testing.assert_close(pe[0, :32], pe[1, :32])


@pytest.mark.slow  # flex attention's first call on a CPU builds its kernel: ~10 s
def test_flex_attention_backbone_matches_eager_for_text_and_occupancy():
    # Flex attention is the other kernel that honours Gemma2's logit soft-capping (SDPA would not).
    config = tiny()
    flex_config = dataclasses.replace(
        config, backbone=dataclasses.replace(config.backbone, attn_implementation=AttentionImpl.FLEX)
    )
    torch.manual_seed(3)
    eager = OccVLA(config).eval()
    flex = OccVLA(flex_config).eval()
    flex.load_state_dict(eager.state_dict())
    assert flex.language_model.config._attn_implementation == "flex_attention"
    batch = random_driving_batch(config, batch_size=2, seed=3)
    with torch.no_grad():
        a = eager.joint_forward(batch.observation, batch.targets, with_occupancy=True)
        b = flex.joint_forward(batch.observation, batch.targets, with_occupancy=True)
    real = batch.targets.attention_mask_BL[:, config.backbone.num_image_tokens :].bool()
    torch.testing.assert_close(b.text_logits_BKV[real], a.text_logits_BKV[real], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(b.query_hidden_BQD, a.query_hidden_BQD, rtol=1e-4, atol=1e-4)


# The dense reference above builds its queries with the same `initial_states`, so it cannot see a
# BEV encoding that never reaches the stream; these two tests can.
def test_queries_with_one_learned_vector_in_different_cells_get_different_states():
    config = tiny()
    torch.manual_seed(4)
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=1, seed=4)
    with torch.no_grad():
        model.stream.queries_QD.copy_(model.stream.queries_QD[:1].expand_as(model.stream.queries_QD))
        initial_QD = model.stream.initial_states(1)[0]
        states_QD = model.joint_forward(batch.observation, batch.targets, with_occupancy=True).query_hidden_BQD[0]
    # Cross-attention only (the tiny preset): a query's state depends on its own input alone, so
    # without the cell's encoding every query would end in the same state.
    assert not config.stream.self_attention
    q = model.stream.num_queries
    for name, rows in (("initial states", initial_QD), ("final states", states_QD)):
        nearest = torch.cdist(rows, rows).add(torch.eye(q) * 1e3).min()
        assert nearest > 1e-3, f"{name}: two query cells coincide ({float(nearest):.2e})"


def test_the_bev_encoding_is_added_to_the_learned_queries_and_moves_the_stream_output():
    config = tiny()
    torch.manual_seed(5)
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=1, seed=5)
    stream = model.stream
    with torch.no_grad():
        ours = model.joint_forward(batch.observation, batch.targets, with_occupancy=True).query_hidden_BQD
        pe_QD = stream.bev_pe_QD.clone()
        # Folding the encoding into the learned queries gives the same initial states, so the same output.
        stream.queries_QD.add_(pe_QD)
        stream.bev_pe_QD.zero_()
        folded = model.joint_forward(batch.observation, batch.targets, with_occupancy=True).query_hidden_BQD
        torch.testing.assert_close(folded, ours, rtol=1e-5, atol=1e-5)
        # Another encoding (the cells' encodings permuted), another output.
        stream.queries_QD.sub_(pe_QD)
        stream.bev_pe_QD.copy_(pe_QD.roll(1, dims=0))
        moved = model.joint_forward(batch.observation, batch.targets, with_occupancy=True).query_hidden_BQD
    assert not torch.allclose(moved, ours, atol=1e-3)


def test_the_bev_encoding_is_recomputed_never_stored_in_a_checkpoint():
    # A fixed function of the grid: a state dict holding it would make every checkpoint carry (and
    # strictly demand) a copy of it.
    stream = OccupancyStream(tiny().stream, (2, 3), 16)
    assert not any("bev_pe" in name for name in stream.state_dict())


def test_the_stream_has_one_state_per_frame_whatever_the_number_of_kv_heads():
    config = tiny()
    assert config.backbone.text_num_kv_heads == 2  # a batch of 3 differs from it: K/V's axes cannot be confused
    model = OccVLA(config).eval()
    with torch.no_grad():
        out = model.prefill(random_driving_batch(config, batch_size=3).observation, with_occupancy=True)
    assert out.query_hidden_BQD.shape[0] == 3
