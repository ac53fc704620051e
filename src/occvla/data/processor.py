"""The one processor: raw camera images, prompt / target text and ego state -> model tensors.

`DrivingDataset` (training, evaluation) and `occvla.eval.predict` (raw images + an ego-state JSON)
both go through it, so the same JPEG and prompt give the same tensors on either path:

  images   decoded, squashed to image_size x image_size (as PaliGemma's processor does), then SigLIP's
           normalisation (x / 255 - 0.5) / 0.5 -> [-1, 1], as float32 (V, 3, H, W)
  text     the PaliGemma layouts of `occvla.data.tokenizer.TextLayout`:
             training   (right-padded): [<image> x N][<bos> prompt \\n][target <eos>][<pad> ...]
             generation (left-padded):  [<pad> ...][<image> x N][<bos> prompt \\n]
           the training layout needs the target (it is a label, `batch.Targets`); the generation
           layout needs only the prompt (`batch.Observation`).

Shape legend: B batch, V camera views, C=3, H=W=image size, L training text length, P prompt length.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from occvla.data.images import read_rgb
from occvla.data.tokenizer import IGNORE_INDEX, TextLayout, TokenizedText

# SigLIP's preprocessing: (x / 255 - 0.5) / 0.5 -> [-1, 1].
IMAGE_MEAN, IMAGE_STD = 0.5, 0.5
_PIXEL_MAX = 255.0


def load_image(path: Path, size: int, where: str, expected_wh: tuple[int, int] | None = None) -> np.ndarray:
    """RGB uint8 (size, size, 3); the image is squashed to a square as PaliGemma's processor does.
    Its header size is checked (against `expected_wh`, the record's, when given) before decoding."""
    return read_rgb(path, f"{where}: camera image {path}", resize_wh=(size, size), expected_wh=expected_wh)


def normalize_views(images_VHWC: np.ndarray) -> torch.Tensor:
    """uint8 (V, H, W, 3) views -> contiguous float32 (V, 3, H, W) in [-1, 1]; the input is not changed
    (the dataset's cached views are read-only)."""
    images_VCHW = torch.from_numpy(images_VHWC.transpose(0, 3, 1, 2).astype(np.float32, order="C"))
    return images_VCHW.div_(_PIXEL_MAX).sub_(IMAGE_MEAN).div_(IMAGE_STD)


def pad_prompts(prompt_ids: Sequence[list[int]], pad_token_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The generation layout: prompts left-padded -> (prompt_ids_BP, prompt_mask_BP)."""
    b, p_len = len(prompt_ids), max(len(p) for p in prompt_ids)
    ids_BP = torch.full((b, p_len), pad_token_id, dtype=torch.long)
    mask_BP = torch.zeros(b, p_len, dtype=torch.long)
    for row, ids in enumerate(prompt_ids):
        p = len(ids)
        ids_BP[row, p_len - p :] = torch.tensor(ids)
        mask_BP[row, p_len - p :] = 1
    return ids_BP, mask_BP


def pad_training_texts(
    texts: Sequence[TokenizedText], pad_token_id: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The training layout right-padded -> (input_ids_BL, attention_mask_BL, token_type_ids_BL, labels_BL)."""
    b, length = len(texts), max(len(t.input_ids) for t in texts)
    input_ids = torch.full((b, length), pad_token_id, dtype=torch.long)
    attention = torch.zeros(b, length, dtype=torch.long)
    token_types = torch.zeros(b, length, dtype=torch.long)  # pads are masked out by attention anyway
    labels = torch.full((b, length), IGNORE_INDEX, dtype=torch.long)
    for row, t in enumerate(texts):
        n = len(t.input_ids)
        input_ids[row, :n] = torch.tensor(t.input_ids)
        attention[row, :n] = 1
        token_types[row, :n] = torch.tensor(t.token_type_ids)
        labels[row, :n] = torch.tensor(t.labels)
    return input_ids, attention, token_types, labels


def pad_label_weights(texts: Sequence[TokenizedText]) -> torch.Tensor | None:
    """The training layout's label weights right-padded -> float32 (B, L), 1.0 wherever a text has none;
    None when no text is weighted (the text loss is then the plain mean)."""
    if all(t.label_weights is None for t in texts):
        return None
    weights = torch.ones(len(texts), max(len(t.input_ids) for t in texts), dtype=torch.float32)
    for row, t in enumerate(texts):
        if t.label_weights is not None:
            weights[row, : len(t.label_weights)] = torch.tensor(t.label_weights)
    return weights


class DrivingProcessor:
    """Images and text of one model's geometry (image size, image tokens, text length) -> tensors."""

    def __init__(self, tokenizer, image_size: int, num_image_tokens: int, max_text_length: int):
        self.image_size = image_size
        self.layout = TextLayout(tokenizer, num_image_tokens, max_text_length)
        self.pad_token_id = tokenizer.pad_token_id

    def load_views(self, paths: Sequence[Path], where: str,
                   expected_wh: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """uint8 (V, H, W, 3): each camera image decoded and resized (not yet normalised: the dataset
        caches this form)."""
        sizes = expected_wh if expected_wh is not None else [None] * len(paths)
        return np.stack([load_image(Path(p), self.image_size, where, wh) for p, wh in zip(paths, sizes, strict=True)])

    def encode_training(self, prompt: str, target: str, where: str = "text",
                        weighted_spans: tuple[tuple[int, int], ...] = (), span_weight: float = 1.0) -> TokenizedText:
        """Both layouts of a (prompt, target) pair; refuses a text longer than max_text_length. The
        target's `weighted_spans` (character spans) weigh `span_weight` in the text loss."""
        return self.layout.encode(prompt, target, where=where, weighted_spans=weighted_spans, span_weight=span_weight)

    def encode_prompt(self, prompt: str, where: str = "text") -> list[int]:
        """The generation layout of a prompt alone: [<image> x N][<bos> prompt \\n]. It is the training
        layout's prefix; the empty target only keeps room for the <eos> generation ends with."""
        return self.layout.encode(prompt, "", where=where).prompt_ids
