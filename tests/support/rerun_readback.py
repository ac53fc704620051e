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


def read_blueprint(path: Path) -> dict[str, dict[str, object]]:
    """The file's default blueprint (RrdReader.blueprints()): {view name: {"class": "3D" / "2D" /
    "TextDocument" / ..., "origin": entity path, "contents": its query lines, "eye": {"position",
    "look_target"} or None}}, plus the panels' states under "panels"; {} when the file carries none."""
    import rerun.chunk

    reader = rerun.chunk.RrdReader(Path(path))
    if not reader.blueprints():
        return {}
    rows: dict[str, dict[str, object]] = defaultdict(dict)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:  # an Archetype:component column (the time columns hold nanoseconds pyarrow won't convert)
                rows[chunk.entity_path][name] = batch.column(name).to_pylist()[-1]
    views: dict[str, dict[str, object]] = {}
    for entity, columns in rows.items():
        if "ViewBlueprint:class_identifier" not in columns:
            continue
        eye = rows.get(f"{entity}/EyeControls3D", {})
        views[columns["ViewBlueprint:display_name"][0]] = {
            "class": columns["ViewBlueprint:class_identifier"][0], "origin": columns["ViewBlueprint:space_origin"][0],
            "contents": rows.get(f"{entity}/ViewContents", {}).get("ViewContents:query"),
            "eye": {k: eye[f"EyeControls3D:{k}"][0] for k in ("position", "look_target")} if eye else None}
    views["panels"] = {entity.strip("/"): next((v[0] for k, v in columns.items() if k.endswith("Blueprint:state")), None)
                       for entity, columns in rows.items() if entity.endswith("_panel")}
    return views
