"""A prepared micro world for the annotate tests (the project's own synth + prepare; 3 train frames
with a meta action) and an oracle LLM server over it."""

from __future__ import annotations

import pytest

from occvla.annotate.frames import SplitFrames

from .llm_server import OracleLLM, oracle_truth

IMAGE_SIZE = 512  # the default; the micro world's 112 px views are sent as they are (never enlarged)


@pytest.fixture(scope="session")
def micro_world(write_micro_prepared):
    world, prepared = write_micro_prepared(2, 9)
    frames = SplitFrames.open(prepared / "train")
    records = list(frames.records(frames.annotatable_tokens()))
    assert len(records) == 3
    return {"world": world, "prepared": prepared, "frames": frames, "records": records,
            "truth": oracle_truth(frames, records, IMAGE_SIZE)}


@pytest.fixture
def llm(micro_world):
    server = OracleLLM(micro_world["truth"])
    with server:
        yield server
