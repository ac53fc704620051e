"""The Rerun recordings of `occvla eval --rerun` and `occvla predict --rerun`: the evaluated frames of the
split as occvla.viz.rerun_split logs them, with what the model said about each one.

eval logs from its own output (predictions.jsonl: generated text, parsed meta action, waypoints per
frame) after the evaluation is complete; the decoded occupancy is not kept per frame there, so an eval
recording has no predicted voxels (predict's has, from its labels.npz).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_occ3d_label
from occvla.eval.results import PREDICTIONS_FILE
from occvla.viz.rerun_split import PredictedFrame, action_text, write_split_recording


def _predicted(row: dict, where: str, occupancy_XYZ: np.ndarray | None = None) -> PredictedFrame:
    try:
        return PredictedFrame(text=row["text"], meta_action=action_text(row["meta_action"]),
                              waypoints_T2=np.asarray(row["waypoints"], dtype=np.float64), occupancy_XYZ=occupancy_XYZ)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(f"{where}: not a prediction row ({exc})") from exc


def read_eval_predictions(eval_dir: Path) -> dict[str, PredictedFrame]:
    """{sample token: prediction} of an eval output folder's predictions.jsonl, in its order."""
    path = Path(eval_dir) / PREDICTIONS_FILE
    predictions = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataFormatError(f"{path} line {number}: not valid JSON ({exc})") from exc
        if not isinstance(row, dict) or "sample_token" not in row:
            raise DataFormatError(f"{path} line {number}: a prediction row needs a sample_token")
        predictions[row["sample_token"]] = _predicted(row, f"{path} line {number}")
    return predictions


def write_eval_recording(split_dir: Path, eval_dir: Path, path: Path) -> Path:
    """Every evaluated frame, each scene on its own time line."""
    predictions = read_eval_predictions(eval_dir)
    return write_split_recording(split_dir, list(predictions), path, f"occvla eval {Path(eval_dir).name}", predictions)


def write_predict_recording(split_dir: Path, result: dict, path: Path) -> Path:
    """One predicted frame of a split (`result`: the prediction JSON), with its decoded occupancy when
    `--occupancy` wrote one."""
    token = result["source"]["sample_token"]
    occupancy = None
    if result["occupancy"] is not None:
        occupancy = load_occ3d_label(Path(result["occupancy"]["labels_npz"]), ("semantics",)).semantics_XYZ
    predicted = _predicted(result, f"the prediction of {token}", occupancy)
    return write_split_recording(split_dir, [token], path, f"occvla predict {token}", {token: predicted})
