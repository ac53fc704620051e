import shutil
from pathlib import Path

import pytest

# CI clones the repo beside a copy of shared/: <repo>/../shared.
SHARED_DIR = Path(__file__).resolve().parents[2] / ".." / "shared"

# A micro world: 3 scenes (2 train, 1 val) of 12 key frames; the 4 + 1 + 6 history / current /
# future window needs 11, so each scene gives 2 frames.
MICRO_SCENES, MICRO_FRAMES, MICRO_IMAGE_PX, MICRO_VAL_FRACTION = 3, 12, 112, "0.34"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return SHARED_DIR


def make_micro_world(out: Path) -> Path:
    from occvla.cli import main

    rc = main(["synth", "--out", str(out), "--scenes", str(MICRO_SCENES), "--frames-per-scene", str(MICRO_FRAMES),
               "--image-size", str(MICRO_IMAGE_PX), "--val-fraction", MICRO_VAL_FRACTION, "--seed", "0",
               "--workers", "1", "--no-progress"])
    assert rc == 0 and (out / "synth_meta.json").is_file()
    return out


@pytest.fixture(scope="session")
def micro_world(tmp_path_factory) -> Path:
    """Read-only for tests: copy it (`world_copy`) before changing anything."""
    return make_micro_world(tmp_path_factory.mktemp("micro") / "world")


@pytest.fixture()
def world_copy(micro_world, tmp_path) -> Path:
    return Path(shutil.copytree(micro_world, tmp_path / "world"))


@pytest.fixture(scope="session")
def micro_splits(micro_world, tmp_path_factory) -> dict[str, Path]:
    """The micro world prepared: {"train": dir, "val": dir} (val reuses the train tokenizer)."""
    from occvla.data.prepare import PrepareSources, prepare_split

    root = tmp_path_factory.mktemp("prepared")
    sources = PrepareSources.synthetic(micro_world)
    splits = {}
    for split in ("train", "val"):
        tokenizer_from = splits["train"] / "tokenizer" if "train" in splits else None
        prepare_split(sources, split, root / split, tokenizer_from=tokenizer_from)
        splits[split] = root / split
    return splits
