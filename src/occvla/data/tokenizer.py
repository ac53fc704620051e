"""Tokenizers and the PaliGemma text layout.

Tiny configs use a byte-level BPE tokenizer trained with the `tokenizers` library on the split's own
text (prompts, targets, QA); byte level means any text round-trips through encode/decode exactly
(newlines included), and the BPE merges are learned deterministically from a sorted corpus. Real
configs use the PaliGemma2 tokenizer from a local directory. Both have the special tokens PaliGemma
uses: <pad> <eos> <bos> <unk> and the image placeholder <image>.

Layout (what PaliGemmaProcessor builds, written here so both tokenizers work):
    training:   [<image> x N][<bos>] prompt "\\n" | target [<eos>]   then right padding
    generation: left padding, then [<image> x N][<bos>] prompt "\\n"
with N = views x image tokens per view. token_type_ids are 0 on the prefix (image + prompt, attended
bidirectionally) and 1 on the target; labels are the target ids, -100 elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from occvla.data.errors import DataFormatError

PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN, IMAGE_TOKEN = "<pad>", "<eos>", "<bos>", "<unk>", "<image>"
# Fixed order, so the special ids are 0..4 in every tiny tokenizer.
SPECIAL_TOKENS: tuple[str, ...] = (PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN, IMAGE_TOKEN)
PROMPT_SEPARATOR = "\n"
IGNORE_INDEX = -100  # label value the cross-entropy skips
PREFIX_TOKEN_TYPE, TARGET_TOKEN_TYPE = 0, 1
DEFAULT_TINY_VOCAB_SIZE = 1024
TOKENIZER_DIRNAME = "tokenizer"


def train_bpe(texts: list[str], vocab_size: int = DEFAULT_TINY_VOCAB_SIZE) -> Tokenizer:
    """The `tokenizers` byte-level BPE behind `build_tiny_tokenizer` (needs no transformers)."""
    if vocab_size < len(SPECIAL_TOKENS) + len(pre_tokenizers.ByteLevel.alphabet()):
        raise ValueError(f"vocab_size must cover the 256 byte tokens and {len(SPECIAL_TOKENS)} specials, got {vocab_size}")
    tokenizer = Tokenizer(models.BPE(unk_token=UNK_TOKEN))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    # Sorted and de-duplicated: the corpus order and repeats of one frame's text must not matter.
    tokenizer.train_from_iterator(sorted(set(texts)), trainer=trainer)
    return tokenizer


def build_tiny_tokenizer(texts: list[str], vocab_size: int = DEFAULT_TINY_VOCAB_SIZE) -> PreTrainedTokenizerFast:
    """Train a byte-level BPE on `texts`; the same texts (in any order) give the same tokenizer."""
    return PreTrainedTokenizerFast(
        tokenizer_object=train_bpe(texts, vocab_size),
        pad_token=PAD_TOKEN,
        eos_token=EOS_TOKEN,
        bos_token=BOS_TOKEN,
        unk_token=UNK_TOKEN,
        additional_special_tokens=[IMAGE_TOKEN],
    )


def load_tokenizer(directory: Path) -> PreTrainedTokenizerBase:
    """A tokenizer saved with a prepared split, or a local PaliGemma2 checkpoint directory."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DataFormatError(f"{directory}: tokenizer directory is missing")
    tokenizer = AutoTokenizer.from_pretrained(str(directory))
    check_tokenizer(tokenizer, str(directory))
    return tokenizer


def check_tokenizer(tokenizer: PreTrainedTokenizerBase, where: str = "tokenizer") -> None:
    for name, token in (("pad", PAD_TOKEN), ("eos", EOS_TOKEN), ("bos", BOS_TOKEN)):
        if getattr(tokenizer, f"{name}_token") != token:
            raise DataFormatError(f"{where}: {name}_token must be {token!r}, got {getattr(tokenizer, f'{name}_token')!r}")
    ids = tokenizer.convert_tokens_to_ids([IMAGE_TOKEN])
    if ids[0] is None or ids[0] == tokenizer.unk_token_id:
        raise DataFormatError(f"{where}: has no {IMAGE_TOKEN!r} token")


@dataclass(frozen=True)
class TokenizedText:
    input_ids: list[int]
    token_type_ids: list[int]
    labels: list[int]
    prompt_ids: list[int]  # the generation prefix: image tokens, bos, prompt, separator
    # Per-position weight of the label in the text loss (1.0 where unweighted); None: every label 1.0.
    label_weights: list[float] | None = None


class TextLayout:
    """Token ids of one (prompt, target) pair in the PaliGemma layout."""

    def __init__(self, tokenizer: PreTrainedTokenizerBase, num_image_tokens: int, max_length: int):
        check_tokenizer(tokenizer)
        if num_image_tokens < 0 or max_length <= num_image_tokens + 2:
            raise ValueError(
                f"max_length {max_length} must exceed the {num_image_tokens} image tokens plus bos and eos"
            )
        self.tokenizer = tokenizer
        self.num_image_tokens = num_image_tokens
        self.max_length = max_length
        self.image_token_id = tokenizer.convert_tokens_to_ids(IMAGE_TOKEN)
        self.pad_token_id = tokenizer.pad_token_id
        # The Rust tokenizer directly: same ids as tokenizer(text, add_special_tokens=False), without
        # the Python wrapper's per-call overhead (a large share of a loader item's time).
        self._backend = getattr(tokenizer, "backend_tokenizer", None)

    def _ids(self, text: str) -> list[int]:
        if self._backend is not None:
            return self._backend.encode(text, add_special_tokens=False).ids
        return self.tokenizer(text, add_special_tokens=False)["input_ids"]

    def _ids_and_offsets(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        """Token ids of `text` and each token's (start, end) character span in it."""
        if self._backend is not None:
            encoding = self._backend.encode(text, add_special_tokens=False)
            return encoding.ids, encoding.offsets
        if not getattr(self.tokenizer, "is_fast", False):
            raise ValueError(f"{type(self.tokenizer).__name__} is a slow tokenizer: weighting target spans "
                             "needs the character offsets only a fast tokenizer gives")
        encoding = self.tokenizer(text, add_special_tokens=False, return_offsets_mapping=True)
        return encoding["input_ids"], encoding["offset_mapping"]

    def encode(self, prompt: str, target: str, where: str = "text",
               weighted_spans: tuple[tuple[int, int], ...] = (), span_weight: float = 1.0) -> TokenizedText:
        """`weighted_spans`: (start, end) character spans of `target` whose tokens (every token that
        overlaps one) get `span_weight` in the text loss; the other labels keep 1.0. The ids do not depend
        on the spans: the target is tokenized whole, as without them."""
        prefix = [self.image_token_id] * self.num_image_tokens + [self.tokenizer.bos_token_id]
        prefix += self._ids(prompt + PROMPT_SEPARATOR)
        weights = None
        if weighted_spans and span_weight != 1.0:
            target_ids, offsets = self._ids_and_offsets(target)
            weights = [1.0] * len(prefix)
            weights += [span_weight if any(s < end and e > start for start, end in weighted_spans) else 1.0
                        for s, e in offsets]
            weights.append(1.0)  # eos
        else:
            target_ids = self._ids(target)
        suffix = target_ids + [self.tokenizer.eos_token_id]
        total = len(prefix) + len(suffix)
        if total > self.max_length:
            # Truncating would cut the meta-action line off the end of a CoT: refuse instead.
            raise ValueError(
                f"{where}: {total} tokens ({self.num_image_tokens} image, {len(prefix) - self.num_image_tokens} "
                f"prompt, {len(suffix)} target) exceed max_text_length {self.max_length}"
            )
        return TokenizedText(
            input_ids=prefix + suffix,
            token_type_ids=[PREFIX_TOKEN_TYPE] * len(prefix) + [TARGET_TOKEN_TYPE] * len(suffix),
            labels=[IGNORE_INDEX] * len(prefix) + suffix,
            prompt_ids=prefix,
            label_weights=weights,
        )
