import subprocess
import sys

import pytest
from transformers import PreTrainedTokenizerFast

from occvla.data.tokenizer import (
    IGNORE_INDEX,
    IMAGE_TOKEN,
    SPECIAL_TOKENS,
    TextLayout,
    build_tiny_tokenizer,
    load_tokenizer,
    train_bpe,
)

CORPUS = [
    "Scene: car 12 m ahead (moving); traffic cone 4 m ahead right.\nHistory: maintain speed, go straight.",
    "Meta action: decelerate, change lane left.",
    "Are there any other cars of the same status as the bus?",
    "Past meta action: accelerate, turn left. Describe the scene and predict the ego vehicle's meta action.",
]


def test_tiny_tokenizer_saves_loads_as_transformers_fast_and_round_trips_text(tmp_path):
    tokenizer = build_tiny_tokenizer(CORPUS * 3, vocab_size=400)
    tokenizer.save_pretrained(tmp_path / "tok")
    loaded = load_tokenizer(tmp_path / "tok")
    assert isinstance(loaded, PreTrainedTokenizerFast)
    assert loaded.convert_tokens_to_ids(list(SPECIAL_TOKENS)) == [0, 1, 2, 3, 4]
    assert (loaded.pad_token_id, loaded.eos_token_id, loaded.bos_token_id) == (0, 1, 2)
    # Text the tokenizer never saw (new words, digits, newlines) still round-trips: byte level.
    for text in CORPUS + ["Scene: bicycle 87 m behind left (without rider).\nQ?  x\n", "héllo 123"]:
        ids = loaded(text, add_special_tokens=False)["input_ids"]
        assert loaded.unk_token_id not in ids
        assert loaded.decode(ids) == text
    assert loaded(IMAGE_TOKEN * 3, add_special_tokens=False)["input_ids"] == [4, 4, 4]
    assert len(loaded) <= 400


def test_same_corpus_in_another_order_and_another_process_gives_the_identical_tokenizer(tmp_path):
    first = train_bpe(CORPUS, vocab_size=400).to_str()
    assert train_bpe(list(reversed(CORPUS)) + CORPUS, vocab_size=400).to_str() == first
    # Rust hash maps are seeded per process: only another process shows the training is deterministic.
    code = (
        "import sys; from occvla.data.tokenizer import train_bpe; "
        f"sys.stdout.write(train_bpe({CORPUS!r}, vocab_size=400).to_str())"
    )
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           env={"PYTHONHASHSEED": "123"}).stdout
    assert other == first


def test_paligemma_layout_puts_images_bos_prompt_newline_then_target_eos():
    tokenizer = build_tiny_tokenizer(CORPUS, vocab_size=400)
    layout = TextLayout(tokenizer, num_image_tokens=6, max_length=200)
    encoded = layout.encode("How many cars?", "Meta action: accelerate, go straight.")
    n_prompt = len(encoded.prompt_ids)
    assert encoded.input_ids[:6] == [4] * 6 and encoded.input_ids[6] == tokenizer.bos_token_id
    assert tokenizer.decode(encoded.input_ids[7:n_prompt]) == "How many cars?\n"
    assert encoded.input_ids[:n_prompt] == encoded.prompt_ids
    assert encoded.input_ids[-1] == tokenizer.eos_token_id
    assert tokenizer.decode(encoded.input_ids[n_prompt:-1]) == "Meta action: accelerate, go straight."
    assert encoded.token_type_ids == [0] * n_prompt + [1] * (len(encoded.input_ids) - n_prompt)
    assert encoded.labels[:n_prompt] == [IGNORE_INDEX] * n_prompt
    assert encoded.labels[n_prompt:] == encoded.input_ids[n_prompt:]
    # The fast path through the Rust tokenizer gives the wrapper's ids.
    for text in CORPUS + ["Scene: bicycle 87 m behind left (without rider).\n"]:
        assert layout._ids(text) == tokenizer(text, add_special_tokens=False)["input_ids"]
    with pytest.raises(ValueError, match="exceed max_text_length 20"):
        TextLayout(tokenizer, num_image_tokens=6, max_length=20).encode("How many cars?", CORPUS[0], where="frame x")
