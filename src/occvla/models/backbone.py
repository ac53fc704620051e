"""The PaliGemma2 backbone: built from a BackboneConfig (random init, offline) or loaded from a local
Hugging Face directory with every key accounted for.

Hugging Face parameter names are kept as they are, so a stock `google/paligemma2-3b-pt-224` download or
a `save_pretrained` directory loads unchanged; OccVLA's own modules live under other prefixes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

from occvla.models.checkpoint import CheckpointKeyError
from occvla.models.config import BackboneConfig


def build_backbone(config: BackboneConfig) -> PaliGemmaForConditionalGeneration:
    """A randomly initialised PaliGemma2 of `config`'s shapes (no download). Honours torch.device contexts,
    so `with torch.device("meta"): build_backbone(...)` builds the 3B shapes without memory."""
    return PaliGemmaForConditionalGeneration(config.to_hf_config())


def count_parameters(module: torch.nn.Module) -> int:
    """Parameters counted once each (PaliGemma ties lm_head to the token embedding)."""
    return sum(p.numel() for p in module.parameters())


# Fields whose values do not change the architecture (a stock checkpoint may carry other special ids).
_NON_SHAPE_FIELDS = {
    "pad_token_id",
    "bos_token_id",
    "eos_token_id",
    "attn_implementation",
    "max_position_embeddings",
}


def check_checkpoint_config(config: BackboneConfig, directory: Path) -> None:
    """Refuse a checkpoint whose architecture differs from `config`, naming every differing field."""
    found = BackboneConfig.from_hf_config(
        PaliGemmaConfig.from_pretrained(directory), attn_implementation=config.attn_implementation
    )
    diffs = [
        f"{f.name}: checkpoint {getattr(found, f.name)!r} != config {getattr(config, f.name)!r}"
        for f in dataclasses.fields(BackboneConfig)
        if f.name not in _NON_SHAPE_FIELDS and getattr(found, f.name) != getattr(config, f.name)
    ]
    if diffs:
        raise ValueError(f"checkpoint {directory} does not match the backbone config: " + "; ".join(diffs))


def load_backbone(
    config: BackboneConfig, directory: str | Path, dtype: torch.dtype = torch.float32
) -> PaliGemmaForConditionalGeneration:
    """Load PaliGemma2 weights from a local directory (safetensors only), failing on any missing,
    unexpected or wrongly shaped key. The tied lm_head is the only key a checkpoint may omit."""
    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(f"{directory} is not a Hugging Face model directory (no config.json)")
    check_checkpoint_config(config, directory)
    model, info = PaliGemmaForConditionalGeneration.from_pretrained(
        directory,
        config=config.to_hf_config(),
        dtype=dtype,
        use_safetensors=True,
        output_loading_info=True,
        local_files_only=True,
    )
    problems = {
        "missing": sorted(info.get("missing_keys", [])),
        "unexpected": sorted(info.get("unexpected_keys", [])),
        "mismatched": sorted(str(k) for k in info.get("mismatched_keys", [])),
        "errors": [str(e) for e in info.get("error_msgs", [])],
    }
    if any(problems.values()):
        listed = "; ".join(f"{kind} keys: {', '.join(keys)}" for kind, keys in problems.items() if keys)
        raise CheckpointKeyError(f"checkpoint {directory} does not match PaliGemma2: {listed}")
    return model
