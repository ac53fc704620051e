"""Running `occvla annotate` from the tests: in this process (fast) or as a subprocess (to kill it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from occvla.cli import main


def annotate_args(split: Path, url: str, out: Path, *extra: str) -> list[str]:
    return ["annotate", str(split), "--endpoint", url, "--model", "test-vlm", "--out", str(out), *extra]


def annotate(split: Path, url: str, out: Path, *extra: str) -> int:
    return main(annotate_args(split, url, out, *extra))


def annotate_subprocess(split: Path, url: str, out: Path, *extra: str, env: dict | None = None,
                        **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "occvla.cli", *annotate_args(split, url, out, *extra)],
                            env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}, **popen)


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def summary(out: Path) -> dict:
    return json.loads(Path(out).with_suffix(".summary.json").read_text())
