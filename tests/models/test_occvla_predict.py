"""predict(): stock HF greedy generation, parsed meta action, planning head; occupancy only when asked,
from the prefill cache, equal to the joint training forward's; text and waypoints unaffected by it."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from transformers import PaliGemmaForConditionalGeneration

from occvla.core.meta_action import FALLBACK_META_ACTION, MetaAction
from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny

from ..support.random_batch import random_driving_batch

MAX_NEW_TOKENS = 12


@pytest.fixture(scope="module")
def setup():
    tokenizer = build_tiny_tokenizer(["Meta action: decelerate, turn left. A car waits at the crossing."])
    config = tiny().with_tokenizer(tokenizer)
    assert config.backbone.vocab_size == len(tokenizer)
    torch.manual_seed(0)
    model = OccVLA(config).eval().attach_tokenizer(tokenizer)
    return config, model, random_driving_batch(config, batch_size=2, seed=5)


def test_predict_gives_the_same_text_and_waypoints_with_occupancy_on_and_off(setup):
    config, model, batch = setup
    off = model.predict(batch.observation, with_occupancy=False, max_new_tokens=MAX_NEW_TOKENS)
    on = model.predict(batch.observation, with_occupancy=True, max_new_tokens=MAX_NEW_TOKENS)
    assert off.occupancy_BXYZ is None
    assert on.texts == off.texts and all(on.texts)  # 12 greedy tokens, no early eos
    assert torch.equal(on.waypoints_BT2, off.waypoints_BT2)
    assert on.waypoints_BT2.shape == (2, 6, 2)
    assert on.occupancy_BXYZ.shape == (2, *config.grid_xyz) and on.occupancy_BXYZ.dtype == torch.int64
    # A random model writes no meta action: the flagged fallback, never an exception.
    assert on.meta_action_parsed == [False, False] and on.meta_actions == [FALLBACK_META_ACTION] * 2


def test_predict_text_is_stock_paligemma_generate_text(setup):
    config, model, batch = setup
    stock = PaliGemmaForConditionalGeneration(config.backbone.to_hf_config()).eval()
    stock.load_state_dict(model.backbone.state_dict())  # same weights, no OccVLA modules attached
    with torch.no_grad():
        sequences = stock.generate(**model.generate_inputs(batch.observation, MAX_NEW_TOKENS))
    new = sequences[:, batch.observation.prompt_ids_BP.shape[1] :]
    eos = model.config.backbone.eos_token_id
    expected = []
    for row in new.tolist():
        row = row[: row.index(eos)] if eos in row else row
        expected.append(model.tokenizer.decode(row, skip_special_tokens=True))
    assert model.predict(batch.observation, max_new_tokens=MAX_NEW_TOKENS).texts == expected


def test_occupancy_from_the_prefill_cache_equals_the_joint_training_forward(setup):
    _, model, batch = setup
    with torch.no_grad():
        generated = model._generate(batch.observation, MAX_NEW_TOKENS)  # predict's own generate call and its cache
        from_cache = model.occupancy_from_cache(generated.cache, batch.observation.prompt_ids_BP, batch.observation.prompt_mask_BP)
        joint = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
    torch.testing.assert_close(from_cache, joint.query_hidden_BQD, rtol=1e-5, atol=1e-5)
    classes_cache = model.occ_head(from_cache).argmax(dim=1)
    classes_joint = joint.occ_logits_BCXYZ.argmax(dim=1)
    # Class ids agree wherever the top two logits are not within float rounding of each other.
    top2 = joint.occ_logits_BCXYZ.topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1]) > 1e-4
    assert clear.float().mean() > 0.99
    assert torch.equal(classes_cache[clear], classes_joint[clear])
    # predict(with_occupancy=True) returns exactly that decode.
    assert torch.equal(
        model.predict(batch.observation, with_occupancy=True, max_new_tokens=MAX_NEW_TOKENS).occupancy_BXYZ, classes_cache
    )


def test_predict_without_a_tokenizer_is_a_clear_error(setup):
    config, _, batch = setup
    with pytest.raises(ValueError, match="attach_tokenizer"):
        OccVLA(config).eval().predict(batch.observation)


@settings(max_examples=200, deadline=None)
@given(texts=st.lists(st.text(), min_size=1, max_size=4), index=st.integers(0, 17))
def test_reading_meta_actions_from_any_generated_text_never_raises(texts, index):
    action = MetaAction.from_joint_id(index)
    texts = [*texts, "The light is red.\n" + action.to_text()]
    velocity_B, direction_B, actions, parsed = OccVLA._parse(texts)
    assert velocity_B.shape == direction_B.shape == (len(texts),)
    assert actions[-1] == action and parsed[-1]
    for a, ok in zip(actions, parsed, strict=True):
        assert ok or a == FALLBACK_META_ACTION


def test_prefill_skips_the_occupancy_stream_unless_asked(setup):
    _, model, batch = setup
    with torch.no_grad():
        plain = model.prefill(batch.observation)
        joint = model.prefill(batch.observation, with_occupancy=True)
    assert plain.query_hidden_BQD is None and plain.occ_logits_BCXYZ is None  # zero cost at inference
    assert joint.query_hidden_BQD is not None


def test_the_pooled_visual_input_is_the_mean_over_image_tokens_only(setup):
    config, model, _ = setup
    image, n = config.backbone.image_token_id, config.backbone.num_image_tokens
    # n image tokens whose hidden state is their index, then text tokens with ids above and below the
    # image token's (they must not count) carrying large values
    ids = torch.tensor([[image] * n + [image + 3, image - 2]])
    hidden = torch.cat([torch.arange(n, dtype=torch.float32), torch.tensor([1e3, 1e4])]).view(1, -1, 1)
    torch.testing.assert_close(model.pooled_visual(hidden, ids), torch.tensor([[(n - 1) / 2]]))
