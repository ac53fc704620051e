"""A prepared micro world for the ablation tests, written by the project's own synth + prepare.

2 scenes x 12 key frames: after the 4-frame history and 6-frame future window each scene keeps 2
frames; the synthetic world puts one scene in train and one in val.
"""

from __future__ import annotations

from pathlib import Path

import pytest

MICRO_SCENES, MICRO_FRAMES, MICRO_IMAGE_PX = 2, 12, 112


@pytest.fixture(scope="session")
def micro_prepared(write_micro_prepared) -> Path:
    """A directory with prepared train/ and val/ splits (val tokenized with train's tokenizer)."""
    _, prepared = write_micro_prepared(MICRO_SCENES, MICRO_FRAMES, MICRO_IMAGE_PX)
    return prepared
