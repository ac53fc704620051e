"""The base's pretrained occupancy stream: a stage-2 run's queries, BEV encoding and occupancy
projector, shipped as a weights-only checkpoint that `occ_stream_from` takes (issue 24: a demo should
start from queries that already know where cars are, as a pretrained model would).

The VLM that trained beside the stream in that run is not shipped (the base's VLM is the exported
backbone), nor the run's optimizer or RNG state.
"""

from __future__ import annotations

from pathlib import Path

from safetensors.torch import save_file

from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_FILE,
    MODEL_FILE,
    TRAINER_FILE,
    TrainerState,
    fsync_write_text,
    load_model_weights,
    load_trainer_state,
    manifest_text,
    step_dir_name,
    trainer_json,
)
from occvla.models.config_io import MODEL_CONFIG_FILE
from occvla.train.occ_stream_init import is_stream_key

STREAM_DIR = "occupancy_stream"  # in the base folder
STREAM_RUN = "stream"  # in the pretraining root


def copy_occupancy_stream(source: Path, out: Path) -> Path:
    """The stream keys of the stage-2 checkpoint `source` as a checkpoint folder under `out` (weights,
    the run's model config.json, trainer.json with a note, the manifest). Returns its step directory."""
    weights = {k: v.contiguous() for k, v in load_model_weights(source).items() if is_stream_key(k)}
    if not weights:
        raise ValueError(f"{source}: no occupancy stream keys: not a stage-2 OccVLA checkpoint")
    trainer = load_trainer_state(source)
    note = (f"the occupancy stream (queries, BEV encoding, projector) of the stage-2 run's {source.name}, "
            f"without the VLM it trained beside, its optimizer or RNG state: a start for occ_stream_from")
    state = TrainerState(step=trainer.step, samples_seen=trainer.samples_seen, world_size=1, schedule={},
                         config={**trainer.config, "note": note})
    step_dir = Path(out) / CHECKPOINTS_DIR / step_dir_name(state.step)
    step_dir.mkdir(parents=True)
    save_file(weights, str(step_dir / MODEL_FILE))
    fsync_write_text(step_dir / MODEL_CONFIG_FILE, (source / MODEL_CONFIG_FILE).read_text())
    fsync_write_text(step_dir / TRAINER_FILE, trainer_json(state))
    fsync_write_text(step_dir / MANIFEST_FILE, manifest_text(step_dir, state.step))
    return step_dir
