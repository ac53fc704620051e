"""Where a run's data lives: `--data` is a prepared data directory (`train/` and optionally `val/`
prepared splits, as `occvla prepare` writes them), or a single prepared split (no validation)."""

from __future__ import annotations

from pathlib import Path

from occvla.data.errors import DataFormatError
from occvla.data.records import INDEX_FILENAME

TRAIN_DIR, VAL_DIR = "train", "val"


def is_prepared(path: Path) -> bool:
    path = Path(path)
    return (path / INDEX_FILENAME).is_file() or (path / TRAIN_DIR / INDEX_FILENAME).is_file()


def locate_splits(data: Path) -> tuple[Path, Path | None]:
    """(train split, val split or None)."""
    data = Path(data)
    if (data / INDEX_FILENAME).is_file():
        return data, None
    train = data / TRAIN_DIR
    if not (train / INDEX_FILENAME).is_file():
        raise DataFormatError(f"{data}: neither a prepared split nor a directory with a prepared {TRAIN_DIR}/ split")
    val = data / VAL_DIR
    return train, (val if (val / INDEX_FILENAME).is_file() else None)
