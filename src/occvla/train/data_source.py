"""Which data a run trains on, recorded in the run directory so that `--resume` continues on the same.

`--resume` reproduces the uninterrupted run exactly only on the data it started with: the sampler's
order is a function of the dataset's length and the step, so other data under the same step count is a
different run that looks like a continuation. The decision: a resume whose `--data` resolves to
another path than the recorded one is refused, naming both. Data that only moved: edit the path in
`<run>/data_source.json` (a deliberate act, never a silent one), then resume.
"""

from __future__ import annotations

import json
from pathlib import Path

from occvla.atomic_write import hidden_temp, write_text_atomic
from occvla.models.checkpoint import CheckpointError

DATA_SOURCE_FILE = "data_source.json"


def check_resume_data(run_dir: Path, data: Path) -> None:
    """Refuse to resume `run_dir` on other data than it was trained on (runs from before the file
    existed say nothing: there is nothing to compare)."""
    path = Path(run_dir) / DATA_SOURCE_FILE
    if not path.is_file():
        return
    try:
        recorded = json.loads(path.read_text())["data"]
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable record of the run's --data ({type(exc).__name__}: {exc}); "
                              "write {\"data\": \"<the data directory>\"} into it, then resume") from exc
    current = str(Path(data).resolve())
    if recorded != current:
        raise CheckpointError(
            f"{run_dir} was trained on --data {recorded}; resuming it on --data {current} would not continue "
            f"the same run. Resume with --data {recorded}; if that data only moved, put its new path in {path}; "
            "to train on other data, start a new run (another --out)"
        )


def record_data(run_dir: Path, data: Path) -> None:
    path = Path(run_dir) / DATA_SOURCE_FILE
    write_text_atomic(path, json.dumps({"data": str(Path(data).resolve())}, indent=1) + "\n",
                      tmp=hidden_temp(path, "tmp"))
