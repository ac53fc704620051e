"""What an input path is when it is not a regular file, in words for an error message.

`Path.is_file()` is False for a missing file and for a FIFO, a device or a folder alike, so a check
built on it calls all of them "missing"; and opening a FIFO blocks until something writes to it, so
what a path is must be known before it is opened. `os.stat` follows links and never blocks.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def _link_note(path: Path) -> str:
    return f" (a link to {os.readlink(path)})" if path.is_symlink() else ""


def not_a_regular_file(path: Path) -> str | None:
    """None for a regular file (or a link to one); else what it is, to follow the path in a message:
    "is missing", "is missing (a link to x, which does not exist)", "is not a regular file but a FIFO
    (named pipe)", "... but a character device (a link to /dev/zero)"."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        if path.is_symlink():
            return f"is missing (a link to {os.readlink(path)}, which does not exist)"
        return "is missing"
    except OSError as exc:  # a link loop, a path through a file, no permission
        return f"cannot be read ({exc.strerror or exc})"
    if stat.S_ISREG(mode):
        return None
    kind = next((name for test, name in _KINDS if test(mode)), "something else")
    return f"is not a regular file but {kind}{_link_note(path)}"
