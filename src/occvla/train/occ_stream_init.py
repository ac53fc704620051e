"""`occ_stream_from`: stage 2 starting from a pretrained occupancy stream.

A base that ships its occupancy stream (queries, BEV encoding, projector) pretrained lets a fine-tune
start from queries that already know where cars are, as the VLM starts from a pretrained PaliGemma2
and the head's decoder from a trained VQ-VAE. Only those keys are read from the checkpoint named.
"""

from __future__ import annotations

from pathlib import Path

import torch

from occvla.models.checkpoint import CheckpointKeyError, load_model_weights, resolve_checkpoint
from occvla.models.occvla import OccVLA
from occvla.models.trainable import ParamKind, param_kind


def is_stream_key(name: str) -> bool:
    """The occupancy stream's and projector's parameters (trainable.ParamKind QUERIES / OCC_PROJECTOR)."""
    return param_kind(name) in (ParamKind.QUERIES, ParamKind.OCC_PROJECTOR)


def load_occupancy_stream(model: OccVLA, path: Path) -> None:
    """Put an OccVLA checkpoint's occupancy stream and projector into `model`, every such key accounted
    for (missing, unexpected or wrongly shaped keys refused by name); nothing else is touched."""
    source = resolve_checkpoint(path)
    found = {k: v for k, v in load_model_weights(source).items() if k.startswith(("stream.", "occ_head."))
             and not k.startswith("occ_head.decoder.")}
    if not found:
        raise CheckpointKeyError(f"{source}: occ_stream_from holds no 'stream.*' / 'occ_head.*' keys: "
                                 "not an OccVLA checkpoint with an occupancy stream")
    params = dict(model.named_parameters())
    wanted = {k for k in params if is_stream_key(k)}
    missing, unexpected = sorted(wanted - set(found)), sorted(set(found) - wanted)
    mismatched = sorted(f"{k} {tuple(found[k].shape)} != {tuple(params[k].shape)}"
                        for k in wanted & set(found) if found[k].shape != params[k].shape)
    if missing or unexpected or mismatched:
        parts = [f"{kind} keys: {', '.join(keys)}" for kind, keys in
                 (("missing", missing), ("unexpected", unexpected), ("mismatched", mismatched)) if keys]
        raise CheckpointKeyError(f"{source} (occ_stream_from): the occupancy stream does not fit this model: "
                                 + "; ".join(parts))
    with torch.no_grad():
        for name in sorted(wanted):
            params[name].copy_(found[name])
