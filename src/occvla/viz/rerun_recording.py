"""Opening a Rerun recording file (`--rerun FILE.rrd`): the optional rerun-sdk imported on demand, the
file written under a temporary name and renamed into place when the recording is complete.

Nothing here needs a display: the recording is a file, opened later with `rerun FILE.rrd`.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path

from occvla.atomic_write import hidden_temp

APPLICATION_ID = "occvla"
RERUN_EXTRA = "pip install 'occvla[rerun]'"
RRD_SUFFIX = ".rrd"


class RerunUnavailable(ValueError):
    """--rerun was asked for but the rerun-sdk cannot be imported (the optional extra is missing)."""


def import_rerun():
    """The `rerun` module, or RerunUnavailable with a one-line message naming the extra to install."""
    try:
        import rerun
    except ImportError as exc:  # also a broken install (e.g. a pyarrow built for another numpy)
        cause = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise RerunUnavailable(f"--rerun needs the rerun-sdk, which cannot be imported here ({cause}): "
                               f"{RERUN_EXTRA}") from None
    return rerun


def check_rrd_path(path: Path) -> Path:
    """Refused before any work is done: a name that is not FILE.rrd, or a folder where the file goes."""
    path = Path(path)
    if path.suffix != RRD_SUFFIX:
        raise ValueError(f"--rerun {path}: a recording file must end in {RRD_SUFFIX}")
    if path.is_dir():
        raise ValueError(f"--rerun {path}: is a folder, expected a {RRD_SUFFIX} file name")
    existing = next(p for p in (path.parent, *path.parent.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"--rerun {path}: {existing} exists and is not a folder")
    return path


@contextlib.contextmanager
def rerun_recording(path: Path, recording_name: str, blueprint=None) -> Iterator[object]:
    """Yield a RecordingStream that writes `path`: it is saved to `.<name>.partial-<pid>` beside it and
    renamed only after the stream is flushed and closed, so a crash leaves no file that looks complete.
    The recording id follows from the name (the same command writes the same recording id). `blueprint`
    (a rerun.blueprint.Blueprint) goes into the file as the layout the viewer opens it with."""
    rr = import_rerun()
    path = check_rrd_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = hidden_temp(path, "partial")
    recording_id = hashlib.sha256(recording_name.encode()).hexdigest()[:32]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.set_log_time_enabled(False)  # the records' own time lines only: the wall clock of writing is noise
    try:
        rec.save(tmp, default_blueprint=blueprint)
        rec.send_recording_name(recording_name)
        yield rec
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
