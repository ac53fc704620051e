from pathlib import Path

import pytest

from occvla.sim.synth import SynthConfig, synthesize

# A micro world: 2 scenes x 8 key frames, tiny images (the rig, masks and formats are the same at
# any size; 112 / 224 px are exercised by test_rig and the benchmark).
MICRO = {"scenes": 2, "frames_per_scene": 8, "image_size": 32, "seed": 7, "val_fraction": 0.5}


def _build(out: Path, workers: int = 1, **overrides) -> Path:
    synthesize(SynthConfig(out=out, workers=workers, **{**MICRO, **overrides}), progress=False)
    return out


@pytest.fixture(scope="session")
def micro() -> dict:
    return dict(MICRO)


@pytest.fixture(scope="session")
def make_world():
    """build(out, workers=1, **overrides) -> out: a micro world with overrides."""
    return _build


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    return _build(tmp_path_factory.mktemp("synth") / "world")
