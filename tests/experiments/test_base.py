"""The shipped base (issue 13): base/tiny-synthetic, recomputed on its held-out check slice, gives the
numbers its check_slice.json and its model card state, and its VLM has learnt the synthetic world's text.

The slice is synthesised and prepared here (occvla.experiments.base_check), so the test checks the
folder as shipped: its weights, its tokenizer and the code that loads both for training."""

from pathlib import Path

import pytest
import torch

from occvla.data.tokenizer import load_tokenizer
from occvla.experiments.base_check import (
    CARD_FILE,
    CHECK_FILE,
    SECTION_TITLE,
    VQVAE_DIR,
    measure_prepared,
    prepare_slice,
    read_numbers,
    stage1_task,
    text_loss,
)
from occvla.models.checkpoint import VQVAE_DECODER_PREFIX, load_model_weights, resolve_checkpoint
from occvla.models.stage import Stage
from occvla.train.occvla_task import build_model
from occvla.train.stages import resolve_config

BASE = Path(__file__).resolve().parents[2] / "base" / "tiny-synthetic"
# The stored numbers were measured on another run (possibly another thread count): float summation
# order moves them a little, never by these.
IOU_POINTS = 0.5
LOSS_RELATIVE = 0.01

pytestmark = pytest.mark.skipif(not BASE.is_dir(), reason=f"the shipped base folder {BASE} is absent")


def test_the_shipped_vqvae_is_a_released_model_not_a_run():
    """Weights, config, what trained it and the manifest: the optimizer and RNG state are the run's."""
    checkpoint = resolve_checkpoint(BASE / VQVAE_DIR)  # verifies every file against the manifest
    assert sorted(p.name for p in checkpoint.iterdir()) == [
        "config.json", "manifest.json", "model.safetensors", "trainer.json"]
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"vqvae_from={BASE / VQVAE_DIR}"])
    model, _ = build_model(config, load_tokenizer(BASE))
    weights = load_model_weights(checkpoint)
    assert all(torch.equal(v, weights[VQVAE_DECODER_PREFIX + k]) for k, v in model.occ_head.decoder.state_dict().items())


@pytest.fixture(scope="module")
def stated():
    return read_numbers(BASE / CHECK_FILE)


@pytest.fixture(scope="module")
def prepared(stated, tmp_path_factory):
    return prepare_slice(stated.slice, BASE, tmp_path_factory.mktemp("check_slice"))


def test_the_check_slice_recomputes_to_the_numbers_check_slice_json_states(stated, prepared):
    found = measure_prepared(BASE, stated.slice, prepared)
    assert (found.occ_frames, found.text_items, found.text_tokens) == (
        stated.occ_frames, stated.text_items, stated.text_tokens)
    for name in ("occ_miou_pct", "occ_iou_car_pct", "occ_geometric_iou_pct"):
        assert getattr(found, name) == pytest.approx(getattr(stated, name), abs=IOU_POINTS), name
    assert found.text_loss == pytest.approx(stated.text_loss, rel=LOSS_RELATIVE)
    # Greedy generation: a near-tie between two tokens may fall the other way under another summation
    # order, so one item either way (its share of the items) is allowed, never more.
    assert found.cot_items == stated.cot_items
    one_item_pct = 100.0 / stated.cot_items
    for name in ("history_copy_pct", "meta_both_right_pct"):
        assert getattr(found, name) == pytest.approx(getattr(stated, name), abs=one_item_pct + 1e-9), name
    assert abs(found.distinct_meta_actions - stated.distinct_meta_actions) <= 1


def test_the_card_states_the_numbers_of_check_slice_json(stated):
    card = (BASE / CARD_FILE).read_text()
    section = card[card.index(SECTION_TITLE):]
    section = section[: section.find("\n## ", 1)]
    s = stated.slice
    assert f"--seed {s.seed} --scenes {s.scenes} --frames-per-scene {s.frames_per_scene} --image-size {s.image_size}" in section
    assert f"over all {stated.occ_frames} frames" in section
    assert f"mIoU {stated.occ_miou_pct:.2f} %" in section
    assert f"car IoU {stated.occ_iou_car_pct:.2f} %" in section
    assert f"geometric IoU {stated.occ_geometric_iou_pct:.2f} %" in section
    assert f"text loss {stated.text_loss:.4f}" in section
    assert f"the {stated.text_tokens} target tokens\n  of the {stated.text_items} stage-1 items" in section
    assert f"on the {stated.cot_items} CoT items: History line = the prompt's past action on\n  " \
           f"{stated.history_copy_pct:.1f} %, meta action both-right {stated.meta_both_right_pct:.1f} %, " \
           f"{stated.distinct_meta_actions} distinct meta actions said" in section


# The random-initialised comparison needs no more than a few batches: the gap is an order of magnitude.
COMPARED_ITEMS = 16


def test_the_base_vlm_text_loss_is_far_below_a_random_initialised_models(prepared):
    base_items, base_tokens, base_loss = text_loss(stage1_task(prepared, backbone_dir=BASE), COMPARED_ITEMS)
    torch.manual_seed(0)
    items, tokens, random_loss = text_loss(stage1_task(prepared, backbone_dir=None), COMPARED_ITEMS)
    assert (items, tokens) == (base_items, base_tokens) and items == COMPARED_ITEMS  # the same targets
    # A random model scores near a uniform guess (ln of the vocabulary); a trained one far below it.
    assert base_loss < random_loss / 4
