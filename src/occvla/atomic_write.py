"""Atomic writes: a file or a folder is built under a temporary name beside its target and renamed
into place when complete, so a reader (or the next run after a kill) sees the old one or the new one,
never half of either.

Temporary names: `hidden_temp` gives `.<name>.<kind>-<pid>` (`.<name>.<kind>` with pid=False), the
names occvla.output_dir's remove_stale_temps / remove_stale_temps_within delete once their PID is dead
(kinds `partial`, `tmp`, `old`). A caller whose temporaries some other code recognises passes its own
name (a checkpoint's `.tmp-step_N`, cleaned by occvla.train.resume).

A leaf module: it imports nothing from occvla, so every layer may use it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path


def hidden_temp(path: Path, kind: str = "partial", pid: bool = True) -> Path:
    """`.<name>.<kind>-<pid>` beside `path` (`.<name>.<kind>` when `pid` is False: a name the next
    write reuses, for folders no stale-temp cleanup visits)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}" if pid else f".{path.name}.{kind}")


def unique_temp(path: Path, suffix: str) -> Path:
    """A new empty file `.<name>.<random><suffix>` beside `path` (mode 0600), for writers that may
    race on the same target within one process."""
    path = Path(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    return Path(name)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_file_atomic(path: Path, write: Callable[[Path], object], *, tmp: Path | None = None,
                      fsync: bool = False) -> Path:
    """`write(tmp)` (any writer that takes a path: savefig, Image.save, safetensors' save_file), then
    rename `tmp` to `path`; on failure `tmp` is removed and `path` is untouched. `tmp` defaults to
    hidden_temp(path). Returns `path`."""
    path = Path(path)
    tmp = hidden_temp(path) if tmp is None else Path(tmp)
    try:
        write(tmp)
        if fsync:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(path: Path, data: bytes, *, tmp: Path | None = None, fsync: bool = False) -> Path:
    return write_file_atomic(path, lambda t: t.write_bytes(data), tmp=tmp, fsync=fsync)


def write_text_atomic(path: Path, text: str, *, tmp: Path | None = None, fsync: bool = False) -> Path:
    """`text` in the default encoding, as Path.write_text writes it (callers keep their own
    json.dumps, so the bytes are those of a plain write)."""
    return write_file_atomic(path, lambda t: t.write_text(text), tmp=tmp, fsync=fsync)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def swap_dir_in(tmp: Path, target: Path, old: Path) -> None:
    """Rename the complete folder `tmp` to `target`. An existing `target` is first renamed to `old`
    (so it stays whole until the new one is in place), then deleted."""
    tmp, target, old = Path(tmp), Path(target), Path(old)
    if target.exists():
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old)
    else:
        os.replace(tmp, target)


@contextlib.contextmanager
def dir_swapped_in(target: Path, *, tmp: Path | None = None, old: Path | None = None,
                   create: bool = True) -> Iterator[Path]:
    """Yield a temporary folder beside `target` to build it in; on success swap it in (swap_dir_in),
    on any failure delete it, leaving `target` as it was. A leftover at `tmp` (an earlier run of
    this process id) is deleted first; `create` makes the folder (False: the writer creates it).
    `tmp` / `old` default to hidden_temp(target, "partial") / hidden_temp(target, "old")."""
    target = Path(target)
    tmp = hidden_temp(target, "partial") if tmp is None else Path(tmp)
    old = hidden_temp(target, "old") if old is None else Path(old)
    _remove(tmp)
    try:
        if create:
            tmp.mkdir(parents=True)
        yield tmp
        swap_dir_in(tmp, target, old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
