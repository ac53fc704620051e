"""Train one stage from a typed `TrainConfig`: the Python entry point that `occvla train` and the
experiment pipeline (`occvla.experiments.pipeline`) share, so no caller builds `--set` strings."""

from __future__ import annotations

import functools
from pathlib import Path

from occvla.train.config import TrainConfig
from occvla.train.loop import TrainResult, train
from occvla.train.stages import build_task


def train_stage(config: TrainConfig, data: Path, run_dir: Path, *, resume: str | None = None,
                progress: bool = True, record_data: bool = False) -> TrainResult:
    """Train `config` on `data` (a prepared directory; for the VQ-VAE an Occ3D root) into `run_dir`.
    `resume`: None (fresh), "latest" or a checkpoint. `record_data` writes `data` into the run so a
    later resume on other data is refused (the CLI's --data; the pipeline's runs keep their data
    fixed by construction and do not record it)."""
    builder = functools.partial(build_task, data=data)
    return train(config, builder, run_dir, resume=resume, progress=progress,
                 data=data if record_data else None)
