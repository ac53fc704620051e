"""The one processor: SigLIP normalisation of uint8 views and the PaliGemma layouts (hand cases)."""

import numpy as np
import torch

from occvla.data.processor import DrivingProcessor, normalize_views, pad_prompts, pad_training_texts
from occvla.data.tokenizer import IGNORE_INDEX, build_tiny_tokenizer

CORPUS = ["Past meta action: accelerate, turn left. Describe the scene.", "Meta action: decelerate, go straight."]


def test_views_are_normalised_to_contiguous_float_vchw_in_minus_one_to_one_and_left_untouched():
    views_VHWC = np.array([[[[0, 255, 51]]], [[[102, 153, 204]]]], dtype=np.uint8)  # 2 views of 1 x 1 px
    views_VHWC.flags.writeable = False  # the dataset's cached views are read-only
    images_VCHW = normalize_views(views_VHWC)
    assert images_VCHW.shape == (2, 3, 1, 1) and images_VCHW.dtype == torch.float32 and images_VCHW.is_contiguous()
    expected = torch.tensor([[-1.0, 1.0, -0.6], [-0.2, 0.2, 0.6]]).view(2, 3, 1, 1)
    torch.testing.assert_close(images_VCHW, expected)
    assert views_VHWC[0, 0, 0].tolist() == [0, 255, 51]


def test_the_generation_layout_is_the_training_layouts_prefix_whatever_the_target():
    tokenizer = build_tiny_tokenizer(CORPUS, vocab_size=400)
    processor = DrivingProcessor(tokenizer, image_size=112, num_image_tokens=3, max_text_length=100)
    prompt_ids = processor.encode_prompt(CORPUS[0])
    assert prompt_ids[:4] == [4, 4, 4, tokenizer.bos_token_id]
    assert tokenizer.decode(prompt_ids[4:]) == CORPUS[0] + "\n"
    for target in ("", CORPUS[1]):
        assert processor.encode_training(CORPUS[0], target).prompt_ids == prompt_ids


def test_prompts_are_left_padded_and_training_texts_right_padded():
    tokenizer = build_tiny_tokenizer(CORPUS, vocab_size=400)
    processor = DrivingProcessor(tokenizer, image_size=112, num_image_tokens=2, max_text_length=100)
    texts = [processor.encode_training("a", "b"), processor.encode_training("a longer prompt", "b")]
    ids_BP, mask_BP = pad_prompts([t.prompt_ids for t in texts], tokenizer.pad_token_id)
    short = len(texts[0].prompt_ids)
    pad = ids_BP.shape[1] - short
    assert pad > 0 and mask_BP[0].tolist() == [0] * pad + [1] * short and mask_BP[1].all()
    assert ids_BP[0, :pad].eq(tokenizer.pad_token_id).all() and ids_BP[0, pad:].tolist() == texts[0].prompt_ids
    input_ids, attention, token_types, labels = pad_training_texts(texts, tokenizer.pad_token_id)
    n = len(texts[0].input_ids)
    assert attention[0].tolist() == [1] * n + [0] * (input_ids.shape[1] - n)
    assert input_ids[0, :n].tolist() == texts[0].input_ids and input_ids[0, n:].eq(tokenizer.pad_token_id).all()
    assert labels[0, n:].eq(IGNORE_INDEX).all() and token_types[0, n:].eq(0).all()
    assert labels[1].ne(IGNORE_INDEX).sum() == 2  # the target "b" and <eos>, nothing else
