"""The review tests' data: one micro synthetic scene, prepared, and an annotations file written the way
`occvla annotate` writes it (AnnotationRecord.to_json lines) for the frames that have a meta action.

The split is built once per session (session scope, and every review test module is in one xdist group,
so one worker builds it once); each test gets its own copy of the annotations file, so its own,
empty decisions folder.
"""

from __future__ import annotations

import os
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

from occvla.data.annotated_cot import AnnotationRecord
from occvla.data.cot import UNKNOWN_PAST_TEXT
from occvla.data.records import FrameRecord, read_index, read_record

# Frames 0-3 of a 10-frame scene have a meta action (enough future); two of the four are flagged.
FLAGS = {1: ("History line 'History: keep speed, go straight.' differs from the past action 'unknown'",),
         3: ("description names a truck 12 m ahead; the frame has none within 3 m of it",
             "the car 5 m ahead (in the annotations) is left out")}


@dataclass(frozen=True)
class ReviewData:
    split: Path
    annotations: Path
    tokens: tuple[str, ...]  # annotated frames, split order
    records: dict[str, FrameRecord]

    def flagged(self) -> list[str]:
        return [t for i, t in enumerate(self.tokens) if i in FLAGS]


def _past_text(record: FrameRecord) -> str:
    past = record.past_meta_action
    return UNKNOWN_PAST_TEXT if past is None else f"{past.velocity.text}, {past.direction.text}"


@pytest.fixture(scope="session")
def review_world(tmp_path_factory) -> tuple[Path, str, tuple[str, ...]]:
    """(prepared split, annotations JSONL text, annotated tokens)."""
    from occvla.cli import main as occvla_main
    from occvla.data.prepare import PrepareSources, prepare_split

    root = tmp_path_factory.mktemp("review")
    assert occvla_main(["synth", "--out", str(root / "world"), "--scenes", "1", "--frames-per-scene", "10",
                        "--image-size", "112", "--val-fraction", "0", "--seed", "1", "--workers", "1",
                        "--no-progress"]) == 0
    prepare_split(PrepareSources.synthetic(root / "world"), "train", root / "prep")
    split = root / "prep"
    lines, tokens = [], []
    for entry in read_index(split).entries:
        record = read_record(split, entry.sample_token)
        if record.meta_action is None:
            continue
        lines.append(AnnotationRecord(
            sample_token=record.sample_token, scene_name=record.scene_name, split="train", model="test-vlm",
            prompt_version="v1", image_size=112, description=f"Frame {len(tokens)}: cars around, a pedestrian.",
            chain=record.cot.target, meta_action=record.meta_action.to_text(), past_meta_action=_past_text(record),
            flags=FLAGS.get(len(tokens), ()), prompt_tokens=900, completion_tokens=80).to_json())
        tokens.append(record.sample_token)
    assert len(tokens) == 4, "the micro scene should have four frames with a meta action"
    return split, "\n".join(lines) + "\n", tuple(tokens)


@pytest.fixture
def review_data(review_world, tmp_path) -> ReviewData:
    split, text, tokens = review_world
    annotations = tmp_path / "annotations.jsonl"
    annotations.write_text(text)
    return ReviewData(split, annotations, tokens, {t: read_record(split, t) for t in tokens})


class ServedApp:
    """The app on a real HTTP server (werkzeug, a thread, 127.0.0.1, a free port)."""

    def __init__(self, app):
        from werkzeug.serving import make_server

        self.server = make_server("127.0.0.1", 0, app, threaded=True)
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=10)


@pytest.fixture
def served(review_data):
    from occvla.review.app import create_app
    from occvla.review.session import ReviewSession, ReviewSource

    served = ServedApp(create_app(ReviewSession(ReviewSource(review_data.annotations, review_data.split))))
    yield served, review_data
    served.close()


def copy_split(split: Path, to: Path) -> Path:
    shutil.copytree(split, to, symlinks=True)
    return to


def chromium_or_skip() -> str:
    """Debian's Chromium, or a skip (a failure where OCCVLA_REQUIRE_BROWSER=1: CI must run these tests)."""
    path = "/usr/bin/chromium"
    problem = None
    if not Path(path).is_file():
        problem = f"{path} is missing (apt-get install chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            problem = "playwright is not installed (pip install 'occvla[browser]')"
    if problem is not None:
        if os.environ.get("OCCVLA_REQUIRE_BROWSER") == "1":
            pytest.fail(f"the review page's browser tests are required here (OCCVLA_REQUIRE_BROWSER=1) but {problem}")
        pytest.skip(problem)
    return path
