"""A tiny synthetic world written to disk by the project's own synth, for the scorers that read a
nuScenes dataroot (the nuScenes-format scene builder, the predictions scorer)."""

from pathlib import Path

import pytest

from occvla.sim.synth import SynthConfig, synthesize

# 2 scenes x 16 key frames (10 with a full 3 s future each), 32 px images (the scorers read no image);
# seed 0's scenes both have an intersection
TINY_WORLD = {"scenes": 2, "frames_per_scene": 16, "image_size": 32, "seed": 0, "val_fraction": 0.5}


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drive_world") / "world"
    synthesize(SynthConfig(out=out, workers=1, **TINY_WORLD), progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(write_micro_prepared, tmp_path_factory) -> Path:
    """A tiny random-initialised OccVLA saved as a run (with its tokenizer): a model policy to drive."""
    import shutil

    import torch

    from occvla.data.tokenizer import load_tokenizer
    from occvla.eval.trained_model import save_inference_checkpoint
    from occvla.models.occvla import OccVLA
    from occvla.models.presets import preset

    _, prepared = write_micro_prepared(2, 8)
    run = tmp_path_factory.mktemp("drive_ckpt") / "run"
    torch.manual_seed(0)
    model = OccVLA(preset("tiny").with_tokenizer(load_tokenizer(prepared / "train" / "tokenizer")))
    save_inference_checkpoint(model, run, "tiny")
    shutil.copytree(prepared / "train" / "tokenizer", run / "tokenizer")
    return run
