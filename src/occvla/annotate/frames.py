"""The key frames `annotate` sends, read from a prepared split, and their six views as data URLs."""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from PIL import Image

from occvla.data.images import read_rgb
from occvla.data.records import FrameRecord, SplitIndex, read_index, read_record

JPEG_QUALITY = 85  # ~1/10 of a PNG's bytes at 448 px; the tokens do not depend on it (they follow the size)


@dataclass(frozen=True)
class SplitFrames:
    split_dir: Path
    index: SplitIndex

    @classmethod
    def open(cls, split_dir: Path) -> SplitFrames:
        return cls(Path(split_dir), read_index(split_dir))

    @property
    def dataroot(self) -> Path:
        return Path(self.index.nuscenes_dataroot)

    def annotatable_tokens(self) -> list[str]:
        """Key frames with a meta action (those with a CoT target to write), in the index's order."""
        return [e.sample_token for e in self.index.entries if e.has_meta_action]

    def record(self, token: str) -> FrameRecord:
        return read_record(self.split_dir, token)

    def records(self, tokens: list[str]) -> Iterator[FrameRecord]:
        for token in tokens:
            yield self.record(token)


def scaled_size(width: int, height: int, longer_side: int) -> tuple[int, int]:
    """(w, h) with the longer side `longer_side` px and the aspect kept; never enlarged."""
    scale = min(1.0, longer_side / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def view_data_urls(record: FrameRecord, dataroot: Path, longer_side: int) -> list[str]:
    """The six camera images (constants.CAMERA_NAMES order) downscaled and JPEG-encoded, as
    `data:image/jpeg;base64,...` URLs. Deterministic bytes for one Pillow version, so the cache key
    (which hashes them) is stable across runs."""
    urls = []
    for camera in record.cameras:
        size = scaled_size(camera.width, camera.height, longer_side)
        rgb = read_rgb(dataroot / camera.path, f"camera image {dataroot / camera.path} ({camera.name})", resize_wh=size,
                       expected_wh=(camera.width, camera.height))
        buffer = io.BytesIO()
        Image.fromarray(rgb).save(buffer, format="JPEG", quality=JPEG_QUALITY)
        urls.append("data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode("ascii"))
    return urls
