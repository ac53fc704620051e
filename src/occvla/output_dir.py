"""Output folders: who may replace one, one writer at a time, paths kept inside, dead writers' leftovers.

Every command that writes a folder (synth, prepare, train, eval, demo, ablation) goes through here.

- Marker: each such folder holds `.occvla-output.json` (`{"command": "prepare", ...}`). `--overwrite`
  replaces a folder only when the same command wrote it (or it is empty), and never one that is, holds
  or lies inside one of the command's inputs: not the world being prepared, not the run being
  evaluated, not a home directory given as --out by mistake.
- Lock: `.<name>.lock` beside the folder, flock-ed for the whole write with the holder's PID inside;
  a second writer is refused at once, naming that PID. Beside, not inside: prepare, eval and synth
  build the folder under a temporary name and rename it into place, which would swap a lock inside it
  away. flock dies with its process, so a SIGKILLed writer never blocks the next one; a clean exit
  deletes the file.
- Inside: a path with a name taken from data in it must resolve inside its folder.
- Leftovers: `.<name>.partial-<pid>`, `.<name>.old-<pid>` and `.<name>.tmp-<pid>` of a dead PID are
  deleted by the next writer of that folder; those of a live PID are left alone.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path

from occvla.atomic_write import write_text_atomic

MARKER_FILE = ".occvla-output.json"
MARKER_FORMAT = 1
LOCK_SUFFIX = ".lock"
# How the commands name their temporaries: occvla.atomic_write.hidden_temp (prepare, eval, synth, ablation, a run).
_TEMP_NAME = re.compile(r"\.(?P<name>.+)\.(?P<kind>partial|old|tmp)-(?P<pid>[0-9]+)")


class OutputError(ValueError):
    """An output folder cannot be written as asked; the message names the folder and why."""


class OutputBusyError(OutputError):
    """Another process is writing the same output folder."""


# --- marker and the overwrite rule ---------------------------------------------------------------
def write_marker(folder: Path, command: str) -> None:
    """Mark `folder` as written by `occvla <command>` (content fixed, so reruns stay byte-identical)."""
    path = Path(folder) / MARKER_FILE
    write_text_atomic(path, json.dumps({"command": command, "format": MARKER_FORMAT}) + "\n",
                      tmp=path.with_name(f"{MARKER_FILE}.partial"))


def _marker_command(folder: Path) -> str | None:
    path = folder / MARKER_FILE
    if not path.is_file():
        return None
    try:
        content = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        content = None
    if not (isinstance(content, dict) and isinstance(content.get("command"), str)):
        raise OutputError(f"{folder}: --overwrite refused: its marker {path} is unreadable, so what wrote the "
                          f"folder is unknown; delete the folder yourself or choose another --out")
    return content["command"]


def _overlap(out: Path, path: Path) -> str | None:
    if out == path:
        return "is"
    if out in path.parents:
        return "contains"
    if path in out.parents:
        return "lies inside"
    return None


def check_replaceable(out: Path, command: str, inputs: Mapping[str, Path | None] | None = None) -> None:
    """Refuse, naming `out` and why, unless `--overwrite` may delete the existing `out`: a real folder,
    empty or marked as written by `command`, that neither is, holds nor lies inside an input.
    `inputs`: what the command reads, by the name the message gives it (e.g. "--checkpoint")."""
    out = Path(out)
    resolved = out.resolve()
    for role, path in (inputs or {}).items():
        if path is None:
            continue
        relation = _overlap(resolved, Path(path).resolve())
        if relation is not None:
            raise OutputError(f"{out}: --overwrite refused: it {relation} {role} ({path}), which this command "
                              f"reads; choose another --out")
    if out.is_symlink() or not out.is_dir():
        raise OutputError(f"{out}: --overwrite refused: it is not a folder (a file or a link); choose another --out")
    if not any(out.iterdir()):
        return  # nothing to lose
    written_by = _marker_command(out)
    if written_by is None:
        raise OutputError(f"{out}: --overwrite refused: it has no {MARKER_FILE}, so `occvla {command}` did not "
                          f"write it; delete it yourself if it is disposable, or choose another --out")
    if written_by != command:
        raise OutputError(f"{out}: --overwrite refused: `occvla {written_by}` wrote it, not `occvla {command}`; "
                          f"choose another --out")


# --- one writer per folder -----------------------------------------------------------------------
def lock_path(out: Path) -> Path:
    out = Path(out).resolve()
    return out.parent / f".{out.name}{LOCK_SUFFIX}"


def _holder(fd: int) -> str:
    try:
        content = json.loads(os.pread(fd, 4096, 0).decode())
        return f"PID {int(content['pid'])} (occvla {content['command']})"
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        return "a process that has not yet written its PID"


def _acquire(path: Path, out: Path, command: str) -> int:
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise OutputBusyError(f"{out}: another writer holds it: {holder}, lock {path}; wait for it to finish "
                                  f"or choose another --out") from None
        # A holder that finished between our open and our flock has deleted the file we locked: retry.
        try:
            current = os.stat(path)
        except FileNotFoundError:
            current = None
        mine = os.fstat(fd)
        if current is not None and (current.st_dev, current.st_ino) == (mine.st_dev, mine.st_ino):
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps({"pid": os.getpid(), "command": command}).encode(), 0)
            return fd
        os.close(fd)


@contextlib.contextmanager
def output_lock(out: Path, command: str) -> Iterator[None]:
    """Hold the lock of output folder `out` for `occvla <command>` (OutputBusyError when taken)."""
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = _acquire(path, Path(out), command)
    try:
        yield
    finally:
        # Deleted while still held, so a process that opened it meanwhile sees a stale inode and retries.
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)


# --- paths inside their folder -------------------------------------------------------------------
def inside(folder: Path, path: Path) -> Path:
    """`path`, once checked to resolve inside `folder` (a name taken from data cannot lead out of it)."""
    root, target = Path(folder).resolve(), Path(path).resolve()
    if root not in target.parents:
        raise OutputError(f"{path}: resolves to {target}, outside the output folder {folder}; refusing to write it")
    return Path(path)


# --- what dead writers left ----------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_stale_temps(out: Path) -> list[Path]:
    """Delete the temporaries of `out` that dead writers left beside it; -> those deleted. Call it with
    the lock of `out` held. A dead writer's `.old-` folder is kept while `out` is missing: it is then
    the previous complete output, renamed away just before the crash, and its only copy."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    removed = []
    for entry in sorted(out.parent.iterdir()):
        match = _TEMP_NAME.fullmatch(entry.name)
        if match is None or match["name"] != out.name or _pid_alive(int(match["pid"])):
            continue
        if match["kind"] == "old" and not out.exists():
            continue
        _remove(entry)
        removed.append(entry)
    return removed


def remove_stale_temps_within(folder: Path) -> list[Path]:
    """Delete the PID-named temporaries of dead writers directly inside `folder` (a run directory written
    in place); -> those deleted. Call it with the lock of `folder` held."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in sorted(folder.iterdir()):
        match = _TEMP_NAME.fullmatch(entry.name)
        if match is not None and not _pid_alive(int(match["pid"])):
            _remove(entry)
            removed.append(entry)
    return removed
