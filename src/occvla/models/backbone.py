"""The PaliGemma2 backbone: built from a BackboneConfig (random init, offline) or loaded from a local
Hugging Face directory with every key accounted for.

Hugging Face parameter names are kept as they are, so a stock `google/paligemma2-3b-pt-224` download or
a `save_pretrained` directory loads unchanged; OccVLA's own modules live under other prefixes.

A directory's files are checked before transformers reads them (config.json, the safetensors index, every
shard's header, the token embedding's rows against config.json's vocab_size), so a bad one is refused
in one line naming the file and what is wrong, as occvla.models.checkpoint does for its own format,
rather than by transformers' or safetensors' own error (which names neither).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch
from huggingface_hub.errors import StrictDataclassError
from safetensors import SafetensorError, safe_open
from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

from occvla.models.checkpoint import CheckpointError, CheckpointKeyError
from occvla.models.config import AttentionImpl, BackboneConfig
from occvla.models.config_io import ModelConfigError

HF_CONFIG_FILE = "config.json"
HF_WEIGHTS_FILE = "model.safetensors"  # transformers reads this one when present, else the index's shards
HF_INDEX_FILE = "model.safetensors.index.json"
PALIGEMMA_MODEL_TYPE = "paligemma"
_EMBEDDING_SUFFIX = "embed_tokens.weight"  # the token embedding, under the hub's or transformers 5's prefix
_KEYS_SHOWN = 5  # of a long list of keys, the first few name the problem
_CAUSE_CHARS = 300  # of a third-party error's text, as much as one readable line holds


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


def read_backbone_config(directory: str | Path,
                         attn_implementation: AttentionImpl = AttentionImpl.EAGER) -> BackboneConfig:
    """The BackboneConfig a local Hugging Face PaliGemma2 directory's config.json describes; a missing,
    malformed or non-PaliGemma file is refused naming it."""
    directory = Path(directory)
    path = directory / HF_CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{directory} is not a Hugging Face model directory (no {HF_CONFIG_FILE})")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ModelConfigError(f"{path}: not valid JSON ({_cause(exc)})") from None
    if not isinstance(data, dict):
        raise ModelConfigError(f"{path}: must be a JSON object, it holds a {type(data).__name__}")
    if data.get("model_type") != PALIGEMMA_MODEL_TYPE:
        # transformers only warns and reads the fields it knows: another model would load as PaliGemma.
        raise ModelConfigError(f"{path}: model_type must be {PALIGEMMA_MODEL_TYPE!r} (a PaliGemma2 checkpoint), "
                               f"got {data.get('model_type')!r}")
    try:
        hf = PaliGemmaConfig.from_pretrained(str(directory))
        return BackboneConfig.from_hf_config(hf, attn_implementation=attn_implementation)
    except (OSError, ValueError, TypeError, KeyError, AttributeError, StrictDataclassError) as exc:
        raise ModelConfigError(f"{path}: not a usable PaliGemma2 config ({_cause(exc)})") from None


def check_checkpoint_config(config: BackboneConfig, directory: Path) -> None:
    """Refuse a checkpoint whose architecture differs from `config`, naming every differing field."""
    found = read_backbone_config(directory, config.attn_implementation)
    diffs = [
        f"{f.name}: checkpoint {getattr(found, f.name)!r} != config {getattr(config, f.name)!r}"
        for f in dataclasses.fields(BackboneConfig)
        if f.name not in _NON_SHAPE_FIELDS and getattr(found, f.name) != getattr(config, f.name)
    ]
    if diffs:
        raise ValueError(f"checkpoint {directory} does not match the backbone config: " + "; ".join(diffs))


def _cause(exc: BaseException) -> str:
    """A third-party error as one line (transformers' field validation errors span several)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= _CAUSE_CHARS else text[: _CAUSE_CHARS - 3] + "..."


def _shown(keys: list[str]) -> str:
    more = f" (and {len(keys) - _KEYS_SHOWN} more)" if len(keys) > _KEYS_SHOWN else ""
    return ", ".join(keys[:_KEYS_SHOWN]) + more


def _weight_files(directory: Path) -> tuple[list[Path], dict[str, str] | None]:
    """(the safetensors files transformers will read, the index's tensor -> shard map or None)."""
    if (directory / HF_WEIGHTS_FILE).is_file():
        return [directory / HF_WEIGHTS_FILE], None
    index = directory / HF_INDEX_FILE
    if not index.is_file():
        raise CheckpointError(f"{directory} holds no safetensors weights (neither {HF_WEIGHTS_FILE} nor "
                              f"{HF_INDEX_FILE}); occvla loads safetensors only")
    try:
        data = json.loads(index.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{index}: not valid JSON ({_cause(exc)})") from None
    weight_map = data.get("weight_map") if isinstance(data, dict) else None
    if not (isinstance(weight_map, dict) and weight_map
            and all(isinstance(k, str) and isinstance(v, str) for k, v in weight_map.items())):
        raise CheckpointError(f"{index}: field 'weight_map' must map each tensor name to its shard file, "
                              f"got {str(weight_map)[:200]}")
    shards = sorted(set(weight_map.values()))
    missing = [name for name in shards if not (directory / name).is_file()]
    if missing:
        raise CheckpointError(f"{index} names shard(s) missing from {directory}: {_shown(missing)}")
    return [directory / name for name in shards], weight_map


def check_weight_files(config: BackboneConfig, directory: str | Path) -> None:
    """Refuse, naming the file, a directory whose safetensors weights transformers could not read: no
    weights, a malformed index or one naming absent shards or tensors, a shard whose header is corrupt
    or whose data is cut short, or a token embedding whose rows are not config.json's vocab_size."""
    directory = Path(directory)
    files, weight_map = _weight_files(directory)
    embedding: tuple[Path, str, int] | None = None
    for file in files:
        try:
            with safe_open(str(file), framework="pt") as f:  # reads and checks the header only
                keys = set(f.keys())
                for key in sorted(k for k in keys if k.endswith(_EMBEDDING_SUFFIX)):
                    embedding = (file, key, f.get_slice(key).get_shape()[0])
        except (SafetensorError, OSError) as exc:
            raise CheckpointError(f"{file}: not a readable safetensors file ({exc})") from None
        if weight_map is not None:
            absent = sorted(k for k, shard in weight_map.items() if directory / shard == file and k not in keys)
            if absent:
                raise CheckpointError(f"{directory / HF_INDEX_FILE} maps tensor(s) to {file.name} that it does "
                                      f"not hold: {_shown(absent)}")
    if embedding is not None and embedding[2] != config.vocab_size:
        file, key, rows = embedding
        raise CheckpointError(f"{directory / HF_CONFIG_FILE}: vocab_size {config.vocab_size} does not match the "
                              f"token embedding's {rows} rows ({file.name}: {key})")


def load_backbone(
    config: BackboneConfig, directory: str | Path, dtype: torch.dtype = torch.float32
) -> PaliGemmaForConditionalGeneration:
    """Load PaliGemma2 weights from a local directory (safetensors only), failing on any missing,
    unexpected or wrongly shaped key. The tied lm_head is the only key a checkpoint may omit."""
    directory = Path(directory)
    check_checkpoint_config(config, directory)
    check_weight_files(config, directory)
    model, info = PaliGemmaForConditionalGeneration.from_pretrained(
        directory,
        config=config.to_hf_config(),
        dtype=dtype,
        use_safetensors=True,
        output_loading_info=True,
        local_files_only=True,
        # A wrongly shaped key is then listed in `info` (and refused below, naming it) instead of being
        # raised as transformers' RuntimeError, which names neither the key nor the directory.
        ignore_mismatched_sizes=True,
    )
    problems = {
        "missing": sorted(info.get("missing_keys", [])),
        "unexpected": sorted(info.get("unexpected_keys", [])),
        "mismatched": sorted(_mismatch(k) for k in info.get("mismatched_keys", [])),
        "errors": [str(e) for e in info.get("error_msgs", [])],
    }
    if any(problems.values()):
        listed = "; ".join(f"{kind} keys: {', '.join(keys)}" for kind, keys in problems.items() if keys)
        raise CheckpointKeyError(f"checkpoint {directory} does not match PaliGemma2: {listed}")
    return model


def _mismatch(entry) -> str:
    """transformers' (key, checkpoint shape, model shape) as one readable item."""
    if isinstance(entry, tuple) and len(entry) == 3:
        key, found, expected = entry
        return f"{key} {tuple(found)} != {tuple(expected)}"
    return str(entry)
