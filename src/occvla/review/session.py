"""What the review page works on: an annotations file, the prepared split its frames come from, and the
decisions folder beside the annotations. No web framework here, so the rules are testable alone.

The annotations and the split are read once, at start (they do not change while a person reviews);
the decisions are read from disk on every request, because another tab, or another reviewer's server
on the same folder, may have written one since. Which frames are decided is a directory listing (cheap
at 34,000 frames); only the decisions a page shows are parsed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from occvla.data.annotated_cot import (
    AnnotationRecord,
    ReviewDecision,
    decisions_dir,
    read_annotations,
    read_decision,
)
from occvla.data.errors import DataFormatError
from occvla.data.records import FrameRecord, SplitIndex, read_index, read_record
from occvla.data.safe_names import check_name

FILTERS = ("all", "flagged", "undecided", "decided")


@dataclass(frozen=True)
class ReviewSource:
    """The two inputs of a review, checked when built."""

    annotations: Path
    split_dir: Path

    def __post_init__(self):
        if not Path(self.annotations).is_file():
            raise DataFormatError(f"{self.annotations}: no annotations file")
        if not Path(self.split_dir).is_dir():
            raise DataFormatError(f"{self.split_dir}: no prepared split folder")


def check_filter(value: str) -> str:
    if value not in FILTERS:
        raise ValueError(f"filter {value!r} is not one of {', '.join(FILTERS)}")
    return value


class ReviewSession:
    """The annotated frames in the split's order, their split records, and the decisions folder."""

    def __init__(self, source: ReviewSource):
        self.source = source
        self.index: SplitIndex = read_index(source.split_dir)
        self.annotations: dict[str, AnnotationRecord] = read_annotations(source.annotations)
        if not self.annotations:
            raise DataFormatError(f"{source.annotations}: holds no annotated frame")
        in_split = {e.sample_token for e in self.index.entries}
        foreign = [t for t in self.annotations if t not in in_split]
        if foreign:
            raise DataFormatError(
                f"{source.annotations}: {len(foreign)} of {len(self.annotations)} annotated frames are not in "
                f"the split {source.split_dir} (first: {foreign[0]}); was it annotated from another split?")
        # The split's order (scene, then frame), so next / previous walk a scene forward in time.
        self.tokens: tuple[str, ...] = tuple(e.sample_token for e in self.index.entries
                                             if e.sample_token in self.annotations)
        self.decisions_folder = decisions_dir(source.annotations)
        self._records: dict[str, FrameRecord] = {}

    @property
    def dataroot(self) -> Path:
        return Path(self.index.nuscenes_dataroot)

    def known(self, token: str) -> bool:
        """`token` is a safe name and one of the annotated frames (a URL's token is checked here first)."""
        try:
            check_name(token, "frame token")
        except DataFormatError:
            return False
        return token in self.annotations

    def record(self, token: str) -> FrameRecord:
        if token not in self._records:  # a dict write of one immutable value: safe across threads
            self._records[token] = read_record(self.source.split_dir, token)
        return self._records[token]

    def decided_tokens(self) -> set[str]:
        """Frames with a decision file (not parsed: a listing)."""
        try:
            names = os.listdir(self.decisions_folder)
        except FileNotFoundError:
            return set()
        return {n[:-len(".json")] for n in names if n.endswith(".json") and not n.startswith(".")}

    def decision(self, token: str) -> ReviewDecision | None:
        return read_decision(self.decisions_folder, token)

    def matching(self, filter_name: str, decided: set[str] | None = None) -> list[str]:
        """The frames a filter shows, in the split's order."""
        check_filter(filter_name)
        decided = self.decided_tokens() if decided is None else decided
        if filter_name == "flagged":
            return [t for t in self.tokens if self.annotations[t].flagged]
        if filter_name == "undecided":
            return [t for t in self.tokens if t not in decided]
        if filter_name == "decided":
            return [t for t in self.tokens if t in decided]
        return list(self.tokens)

    def counts(self, decided: set[str] | None = None) -> dict[str, int]:
        decided = self.decided_tokens() if decided is None else decided
        return {f: len(self.matching(f, decided)) for f in FILTERS}

    def neighbours(self, token: str, filter_name: str) -> tuple[str | None, str | None]:
        """(previous, next) frame of the filter around `token`, by the split's order; `token` itself
        need not match the filter (a frame just decided leaves "undecided", and next still moves on)."""
        matching = set(self.matching(filter_name))
        position = self.tokens.index(token)
        previous = next((t for t in reversed(self.tokens[:position]) if t in matching), None)
        following = next((t for t in self.tokens[position + 1:] if t in matching), None)
        return previous, following
