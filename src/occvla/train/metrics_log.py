"""Run observability on the main process: a JSONL metrics log and TensorBoard scalars.

`metrics.jsonl` holds one JSON object per line: {"kind": "train"|"val", "step": int, ...scalars}.
On resume, lines after the resumed step are dropped first (rewritten atomically) and TensorBoard
purges its events after that step, so a killed-and-resumed run's logs read like one run's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter

from occvla.atomic_write import write_text_atomic

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def read_metrics(run_dir: Path, kind: str | None = None) -> list[dict[str, Any]]:
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in records if kind is None or r["kind"] == kind]


def _truncate_after(path: Path, step: int) -> None:
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            break  # a line torn by the kill: it and anything after are not trusted
        if record.get("step", 0) <= step:
            kept.append(line)
    write_text_atomic(path, "".join(line + "\n" for line in kept), tmp=path.with_name(path.name + ".tmp"))


class MetricsLogger:
    def __init__(self, run_dir: Path, enabled: bool, start_step: int, tensorboard: bool = True):
        self.enabled = enabled
        self._writer = None
        self._file = None
        if not enabled:
            return
        path = Path(run_dir) / METRICS_FILE
        _truncate_after(path, start_step)
        self._file = path.open("a")
        if tensorboard:
            self._writer = SummaryWriter(str(Path(run_dir) / TENSORBOARD_DIR), purge_step=start_step + 1)

    def log(self, kind: str, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"kind": kind, "step": step}
        # JSON has no NaN/inf; keep them visible as strings rather than crash the logger.
        record.update({k: (v if math.isfinite(v) else str(v)) for k, v in scalars.items()})
        assert self._file is not None
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._writer is not None:
            for name, value in scalars.items():
                self._writer.add_scalar(f"{kind}/{name}", value, step)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
