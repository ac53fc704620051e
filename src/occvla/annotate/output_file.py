"""The annotations JSONL as `annotate` appends to it: one line per finished frame, flushed and
fsynced, so a crash loses at most the line being written; on restart a torn last line (no newline
after it) is cut off first, so the next line does not run into it, and the frames already there are
skipped."""

from __future__ import annotations

import os
from pathlib import Path

from occvla.data.annotated_cot import AnnotationRecord, read_annotations


def cut_torn_tail(path: Path) -> bool:
    """Truncate `path` after its last newline; True when something was cut."""
    size = path.stat().st_size
    if size == 0:
        return False
    with open(path, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return False
        # find the last newline, reading backwards in blocks
        end, block = size, 1 << 16
        keep = 0
        while end > 0:
            start = max(0, end - block)
            f.seek(start)
            chunk = f.read(end - start)
            i = chunk.rfind(b"\n")
            if i >= 0:
                keep = start + i + 1
                break
            end = start
        f.truncate(keep)
        f.flush()
        os.fsync(f.fileno())
    return True


def finished_frames(path: Path) -> dict[str, AnnotationRecord]:
    return read_annotations(path) if Path(path).is_file() else {}


class AnnotationAppender:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())

    def append(self, record: AnnotationRecord) -> None:
        self._file.write(record.to_json() + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()
