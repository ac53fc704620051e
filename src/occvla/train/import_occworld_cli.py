"""`occvla import-occworld CHECKPOINT --out RUN`: OccWorld's trained scene VQ-VAE as a VQ-VAE run.

The paper starts from OccWorld's VQ-VAE rather than training one. This reads OccWorld's checkpoint
(`torch.save` of {'state_dict': VAERes2D's, ...}, or of the state dict alone, as its train.py
`load_from` accepts) with `torch.load(weights_only=True)` — tensors and plain containers, never
code — maps every tensor onto SceneVQVAE (occvla.models.occworld_vqvae; any missing or left-over key
is refused by name) and writes RUN/checkpoints/step_00000000/ in the trainer's format: weights,
config.json (the VQ-VAE's config), an empty optimizer state, and trainer.json whose config records
that it was imported, from which file and that file's SHA-256. `occvla train ... --set vqvae_from=RUN`
then takes it like a VQ-VAE trained here.

Exit status: 0 written; 1 refused with a message naming the cause.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import torch

from occvla.constants import OCC_GRID_SHAPE
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    CheckpointError,
    CheckpointKeyError,
    TrainerState,
    list_checkpoints,
    load_state_strict,
    sha256_of,
)
from occvla.models.config_io import config_to_json
from occvla.models.occworld_vqvae import (
    occworld_vqvae_config,
    unwrap_occworld_state,
    vqvae_state_from_occworld,
)
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.models.vqvae import SceneVQVAE
from occvla.output_dir import output_lock
from occvla.train import checkpoint as ckpt

# The preset whose occupancy head OccWorld's VQ-VAE is meant for (the paper's).
PAPER_PRESET = "paligemma2-3b-224"
COMMAND = "import-occworld"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="OccWorld's VQ-VAE checkpoint (.pth, from torch.save)")
    parser.add_argument("--out", required=True, type=Path, help="run directory to write (must hold no checkpoint)")


def load_occworld_file(path: Path) -> object:
    """torch.load with weights_only=True; a file that needs more (pickled classes) is refused."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointKeyError(
            f"{path}: torch.load(weights_only=True) refused it ({reason}): it holds Python objects beyond "
            "tensors and plain containers, and occvla never unpickles code. Where you trust the file, save its "
            "weights alone: torch.save(torch.load(PATH, weights_only=False)['state_dict'], 'vqvae_state.pth')"
        ) from None
    except RuntimeError as exc:
        raise CheckpointKeyError(f"{path}: not a torch.save file ({exc})") from None


def import_occworld(
    checkpoint: Path, out: Path, grid_xy: tuple[int, int] = OCC_GRID_SHAPE[:2]
) -> tuple[Path, SceneVQVAE, list[str]]:
    """-> (the written checkpoint directory, the imported model, notes on what was unwrapped).

    `grid_xy`: the occupancy grid's X, Y (the weights do not fix it; OccWorld's is Occ3D's 200 x 200)."""
    checkpoint, out = Path(checkpoint), Path(out)
    with output_lock(out, COMMAND):  # one writer per run folder, as for `occvla train`
        return _import_locked(checkpoint, out, grid_xy)


def _import_locked(checkpoint: Path, out: Path, grid_xy: tuple[int, int]) -> tuple[Path, SceneVQVAE, list[str]]:
    root = out / CHECKPOINTS_DIR
    if list_checkpoints(root):
        raise CheckpointError(f"{out} already holds checkpoints; import into a new --out")
    source = str(checkpoint)
    state, notes = unwrap_occworld_state(load_occworld_file(checkpoint), source)
    config = occworld_vqvae_config(state, source, grid_xy)
    model = SceneVQVAE(config)
    load_state_strict(model, vqvae_state_from_occworld(state, config, source), source=source)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)  # no state: nothing to resume
    trainer_config = {
        "stage": Stage.VQVAE.value,
        "note": "imported from an OccWorld VQ-VAE checkpoint by `occvla import-occworld`, not trained by occvla",
        "imported_from": str(checkpoint.resolve()),
        "imported_sha256": sha256_of(checkpoint),
        "import_notes": notes,
    }
    state_record = TrainerState(step=0, samples_seen=0, world_size=1, schedule={}, config=trainer_config)
    written = ckpt.save_checkpoint(root, model, optimizer, state_record, keep_last=1,
                                   model_config_json=config_to_json(config))
    return written, model, notes


def run(args: argparse.Namespace) -> int:
    try:
        written, model, notes = import_occworld(args.checkpoint, args.out)
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"occvla import-occworld: error: {exc}", file=sys.stderr)
        return 1
    config = model.config
    fits = "is" if config == preset(PAPER_PRESET).vqvae else "is NOT"
    count = sum(p.numel() for p in model.parameters())
    print(f"occvla import-occworld: {len(model.state_dict())} tensors ({count:,} parameters) -> {written}")
    for note in notes:
        print(f"  {note}")
    print(f"  grid {config.grid_xyz}, base {config.base_channels} x {config.channel_mults}, "
          f"latent {config.latent_dim}, codebook {config.codebook_size}; "
          f"it {fits} the {PAPER_PRESET} preset's VQ-VAE")
    print(f"  use it in stage 2: occvla train ... --set vqvae_from={args.out}")
    return 0
