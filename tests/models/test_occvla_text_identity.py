"""The paper's central claim in code: text never attends to the occupancy stream, so OccVLA's text
logits are bit-identical to stock PaliGemma's with the same weights, stream or no stream."""

import pytest
import torch
from transformers import PaliGemmaForConditionalGeneration

from occvla.models.occvla import OccVLA, position_ids_from_mask
from occvla.models.presets import tiny

from ..support.random_batch import random_driving_batch


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    config = tiny()
    model = OccVLA(config).eval()
    stock = PaliGemmaForConditionalGeneration(config.backbone.to_hf_config()).eval()
    stock.load_state_dict(model.backbone.state_dict())  # strict: the backbone keeps HF names
    return config, model, stock


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_text_logits_equal_stock_paligemma_bit_for_bit_right_and_left_padded(models, dtype):
    config, model, stock = models
    model.to(dtype)
    stock.to(dtype)
    batch = random_driving_batch(config, batch_size=2)
    assert batch.targets.attention_mask_BL[1].sum() < batch.targets.attention_mask_BL.shape[1]  # row 1 is right-padded
    assert batch.observation.prompt_mask_BP[0, 0] == 0  # row 0 is left-padded
    n_img = config.backbone.num_image_tokens
    pixels = batch.observation.images_BVCHW.flatten(0, 1).to(dtype)
    with torch.no_grad():
        # Right-padded training layout, stock called the way Hugging Face users call it.
        with_stream = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
        # (bf16 on a CPU is slow: the stream-off comparison runs in fp32 only.)
        without_stream = model.joint_forward(batch.observation, batch.targets, with_occupancy=False) if dtype == torch.float32 else None
        stock_logits = stock(
            input_ids=batch.targets.input_ids_BL,
            pixel_values=pixels,
            attention_mask=batch.targets.attention_mask_BL,
            token_type_ids=batch.targets.token_type_ids_BL,
        ).logits[:, n_img:]
        real = batch.targets.attention_mask_BL[:, n_img:].bool()
        assert with_stream.occ_logits_BCXYZ is not None
        assert torch.equal(with_stream.text_logits_BKV[real], stock_logits[real])
        if without_stream is not None:
            assert torch.equal(with_stream.text_logits_BKV, without_stream.text_logits_BKV)

        # Left-padded generation layout, stock with the position ids `generate` gives it.
        prompt_stream = model.prefill(batch.observation, with_occupancy=True)
        stock_prompt = stock(
            input_ids=batch.observation.prompt_ids_BP,
            pixel_values=pixels,
            attention_mask=batch.observation.prompt_mask_BP,
            token_type_ids=torch.zeros_like(batch.observation.prompt_ids_BP),
            position_ids=position_ids_from_mask(batch.observation.prompt_mask_BP),
        ).logits[:, n_img:]
        assert torch.equal(prompt_stream.text_logits_BKV, stock_prompt)
    model.float()
    stock.float()


def test_trained_adapters_change_text_but_the_stream_still_does_not(models):
    config, model, stock = models
    saved = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("adapters.", "stream."))}
    batch = random_driving_batch(config, batch_size=2, seed=3)
    try:
        with torch.no_grad():
            base = model.joint_forward(batch.observation, batch.targets, with_occupancy=False).text_logits_BKV
            for p in model.adapters.parameters():
                p.normal_(std=0.05)
            for p in model.stream.parameters():
                p.normal_(std=1.0)
            a = model.joint_forward(batch.observation, batch.targets, with_occupancy=True).text_logits_BKV
            b = model.joint_forward(batch.observation, batch.targets, with_occupancy=False).text_logits_BKV
    finally:
        model.load_state_dict(saved, strict=False)
    assert torch.equal(a, b)
    assert not torch.allclose(a, base)  # the adapters are live on the text path
