"""Model-weight files of OccVLA (safetensors, never pickles) with exact key accounting.

Training checkpoints (optimizer, RNG, data position) are the trainer's (occvla.train.checkpoint); this
file covers what inference and stage hand-offs need: an OccVLA's weights, and the stage-0 VQ-VAE's
decoder going into the occupancy head.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from occvla.models.backbone import CheckpointKeyError

# PaliGemma ties lm_head to the token embedding: one tensor, saved once under the embedding's name.
TIED_ALIASES = ("backbone.lm_head.weight",)
# SceneVQVAE's state-dict prefix of the decoder that the occupancy head reuses.
VQVAE_DECODER_PREFIX = "decoder."


def load_state_strict(module: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """load_state_dict that names every missing, unexpected or wrongly shaped key before touching weights."""
    expected = {k: v for k, v in module.state_dict().items() if k not in TIED_ALIASES}
    given = {k: v for k, v in state.items() if k not in TIED_ALIASES}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    mismatched = sorted(
        f"{k} {tuple(given[k].shape)} != {tuple(expected[k].shape)}"
        for k in set(given) & set(expected)
        if given[k].shape != expected[k].shape
    )
    if missing or unexpected or mismatched:
        parts = [
            f"{kind} keys: {', '.join(keys)}"
            for kind, keys in (("missing", missing), ("unexpected", unexpected), ("mismatched", mismatched))
            if keys
        ]
        raise CheckpointKeyError(f"{source}: " + "; ".join(parts))
    module.load_state_dict(given, strict=False)  # every non-alias key is present: verified above


def save_model_weights(module: nn.Module, path: str | Path) -> None:
    """All weights to one safetensors file, atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().contiguous().cpu() for k, v in module.state_dict().items() if k not in TIED_ALIASES
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_model_weights(module: nn.Module, path: str | Path) -> None:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no weights file at {path}")
    load_state_strict(module, load_file(path), source=str(path))


def load_vqvae_decoder(
    occ_head_decoder: nn.Module, vqvae_state: Mapping[str, torch.Tensor], source: str
) -> None:
    """Put a trained SceneVQVAE's decoder (keys `decoder.*`; encoder and codebook ignored) into the
    occupancy head's decoder, every decoder key accounted for."""
    decoder_state = {
        k[len(VQVAE_DECODER_PREFIX) :]: v
        for k, v in vqvae_state.items()
        if k.startswith(VQVAE_DECODER_PREFIX)
    }
    if not decoder_state:
        raise CheckpointKeyError(f"{source}: no '{VQVAE_DECODER_PREFIX}*' keys: not a SceneVQVAE state dict")
    load_state_strict(occ_head_decoder, decoder_state, source=f"{source} (VQ-VAE decoder)")
