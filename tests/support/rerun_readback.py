"""Reading a .rrd back with rerun-sdk's own reader (rerun.chunk.RrdReader): per entity path, the rows of
each component column, in the order they were logged. Shared by the viz, eval and drive recording tests."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np


def read_recording(path: Path) -> dict[str, dict[str, list]]:
    """{entity path: {"Archetype:component" or a time line name: [one value per logged row]}}; a
    component's value is the list of its instances (one for a pinhole, N for N boxes)."""
    import rerun.chunk

    columns: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rerun.chunk.RrdReader(Path(path)).stream():
        batch = chunk.to_record_batch().to_pydict()
        for name, values in batch.items():
            if name != "rerun.controls.RowId":
                columns[chunk.entity_path][name].extend(values)
    return columns


def mat3x3(flat_column_major) -> np.ndarray:
    """Rerun stores a 3 x 3 matrix as 9 floats, column-major."""
    return np.asarray(flat_column_major, dtype=np.float64).reshape(3, 3).T
