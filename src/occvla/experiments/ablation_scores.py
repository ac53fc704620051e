"""The driving scores of one ablation evaluation (issue 25 item 6), kept beside it in its eval folder:

    OUT/seed_S/eval/<variant>/pdm_score/          frames.jsonl + summary.json: the non-reactive PDMS (v1) and
                                                  EPDMS (v2) of its val predictions (occvla.drive.prediction_scores),
                                                  on the ablation's own world, EP normalised by the expert
    OUT/seed_S/eval/<variant>/drive/              `occvla drive`'s routes/ and summary.{json,md} of the
                                                  checkpoint on the held-out routes (when drive_routes > 0)
    OUT/seed_S/eval/<variant>/driving_scores.json written last: the scalars, the checkpoint they are of and
                                                  the drive settings; a re-run reuses them when both match

Re-evaluating a variant swaps its eval folder in whole, so scores of an older checkpoint never survive
it; an interrupted closed loop resumes at its first unfinished route.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from occvla.atomic_write import dir_swapped_in, write_text_atomic
from occvla.data.nuscenes_source import open_nuscenes
from occvla.data.occ3d import load_scene_split
from occvla.data.prepare_config import PrepareSources
from occvla.drive.drive_policies import OccVLADrivePolicy
from occvla.drive.drive_run import drive_routes
from occvla.drive.nuscenes_scene import NuScenesScenes
from occvla.drive.prediction_scores import (
    check_tokens,
    frame_record,
    read_predictions,
    score_predictions,
    summary,
)
from occvla.eval.results import METRICS_FILE, PREDICTIONS_FILE
from occvla.experiments.ablation_config import AblationConfig
from occvla.experiments.demo_config import DemoDriveSettings
from occvla.experiments.demo_drive import demo_routes
from occvla.experiments.pipeline import WORLD_DIR

SCORES_FILE = "driving_scores.json"
PDM_DIR = "pdm_score"
DRIVE_DIR = "drive"
SPLIT = "val"  # the split the ablation evaluates on
PREDICTION_ROW = "prediction"  # prediction_scores' row of the scored predictions (beside expert, logged ego)
# The scalars an evaluation gains, as the report's per-seed scalars name them.
PDMS, EPDMS, DRIVING_SCORE, ROUTE_COMPLETION = "pdms", "epdms", "driving_score", "route_completion_pct"


def read_scores(eval_folder: Path) -> dict[str, float]:
    """The driving scalars recorded beside an evaluation ({} where none were measured)."""
    path = Path(eval_folder) / SCORES_FILE
    return json.loads(path.read_text())["scalars"] if path.is_file() else {}


def _same_path(recorded, path: str) -> bool:
    return isinstance(recorded, str) and Path(recorded).resolve() == Path(path).resolve()


def _pdm_scores(out: Path, predictions_file: Path, target: Path) -> dict[str, float | int]:
    sources = PrepareSources.synthetic(out / WORLD_DIR)
    predictions = read_predictions(predictions_file)
    scenes = NuScenesScenes(open_nuscenes(sources.nuscenes_dataroot, sources.nuscenes_version),
                            sources.nuscenes_dataroot)
    check_tokens(predictions, scenes, set(load_scene_split(sources.occ3d_root, SPLIT)), predictions_file)
    frames, unscored = score_predictions(predictions, scenes)
    table = summary(frames)
    with dir_swapped_in(target) as tmp:
        (tmp / "frames.jsonl").write_text("".join(json.dumps(frame_record(f)) + "\n" for f in frames))
        (tmp / "summary.json").write_text(json.dumps({"frames": len(frames), "unscored": unscored, **table},
                                                     indent=1, allow_nan=True) + "\n")
    found: dict[str, float | int] = {"pdm_frames": len(frames)}
    # No predicted frame with a full 3 s future: the means are NaN, and the scores are left out (not measured).
    for key, value in ((PDMS, table["pdms"][PREDICTION_ROW]["PDMS"]), (EPDMS, table["epdms"][PREDICTION_ROW]["EPDMS"])):
        if not math.isnan(value):
            found[key] = value
    return found


def _drive(config: AblationConfig, checkpoint: str, target: Path) -> dict[str, float]:
    settings = DemoDriveSettings(routes=config.drive_routes, route_frames=config.drive_route_frames,
                                 max_steps=config.drive_max_steps, world_seed=config.drive_world_seed)
    routes = demo_routes(settings)
    header = (f"World seed {settings.world_seed} (causal world, held out from the ablation's world), {len(routes)} "
              f"routes of {settings.route_frames} logged steps, at most {settings.max_steps} closed-loop steps each.")
    model = OccVLADrivePolicy.load(Path(checkpoint))
    result = drive_routes(routes, model.name, lambda start: model, target, header, resume=True)
    return {DRIVING_SCORE: result.driving_score, ROUTE_COMPLETION: result.route_completion_pct}


def score_evaluation(out: Path, config: AblationConfig, eval_folder: Path) -> str:
    """Score one finished evaluation (or reuse its recorded scores); -> a one-line summary."""
    out, eval_folder = Path(out), Path(eval_folder)
    checkpoint = json.loads((eval_folder / METRICS_FILE).read_text())["checkpoint"]
    record_path = eval_folder / SCORES_FILE
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        if _same_path(record.get("checkpoint"), checkpoint) and record.get("drive") == config.drive_settings:
            return "reused (scored this checkpoint) " + _line(record["scalars"])
    scalars: dict[str, float | int] = _pdm_scores(out, eval_folder / PREDICTIONS_FILE, eval_folder / PDM_DIR)
    if config.drive_routes:
        scalars.update(_drive(config, checkpoint, eval_folder / DRIVE_DIR))
    write_text_atomic(record_path, json.dumps({"checkpoint": checkpoint, "drive": config.drive_settings,
                                               "scalars": scalars}, indent=1, allow_nan=False))
    return _line(scalars)


def _line(scalars: dict) -> str:
    shown = ((PDMS, "PDMS", ".3f"), (EPDMS, "EPDMS", ".3f"), (DRIVING_SCORE, "DS", ".1f"),
             (ROUTE_COMPLETION, "RC %", ".1f"))
    parts = [f"{name} {scalars[key]:{fmt}}" for key, name, fmt in shown if key in scalars]
    return ", ".join(parts) + f" ({scalars.get('pdm_frames', 0)} frames scored)"
