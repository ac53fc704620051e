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
