"""A prepared micro world for the ablation tests, written by the project's own synth + prepare.

2 scenes x 12 key frames: after the 4-frame history and 6-frame future window each scene keeps 2
frames; the synthetic world puts one scene in train and one in val.
"""

from __future__ import annotations

from pathlib import Path

import pytest

MICRO_SCENES, MICRO_FRAMES, MICRO_IMAGE_PX = 2, 12, 112


@pytest.fixture(scope="session")
def micro_prepared(tmp_path_factory) -> Path:
    """A directory with prepared train/ and val/ splits (val tokenized with train's tokenizer)."""
    from occvla.cli import main

    root = tmp_path_factory.mktemp("micro")
    world, prepared = root / "world", root / "prepared"
    assert main(["synth", "--out", str(world), "--scenes", str(MICRO_SCENES), "--frames", str(MICRO_FRAMES),
                 "--image-size", str(MICRO_IMAGE_PX), "--seed", "0", "--workers", "1"]) == 0
    assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(prepared / "train")]) == 0
    assert main(["prepare", "--synthetic", str(world), "--split", "val", "--out", str(prepared / "val"),
                 "--tokenizer-from", str(prepared / "train" / "tokenizer")]) == 0
    return prepared
