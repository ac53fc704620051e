"""Evaluating a trained OccVLA on a prepared split: the paper's metrics, a JSON and a Markdown report.

Driving frames (the CoT task) go through `OccVLA.predict(with_occupancy=...)`: the generated CoT's
meta action is scored against the label (Table 4), the planning head's waypoints by planning L2 and
collision rate in both conventions (Table 1), and the decoded occupancy by the official Occ3D mIoU at
the label resolution (the prediction upsampled to 200 x 200 x 16, camera mask) and at the model grid.
NuScenes-QA questions are generated as answers and scored by exact match (Table 3).

Which frames each number scores (the published protocol; `FrameCounts` reports each set's size):
  NuScenes-QA, Occ3D mIoU   every key frame of the split (scene starts included, their history padded)
  planning L2, collision    ST-P3 / VAD conventions: frames with all 6 future waypoints (VAD's fut_valid_flag);
                            UniAD convention: every driving frame, a missing waypoint adding 0 to the per-step
                            sums, divided by the number of frames (UniAD's PlanningMetric)
  meta-action accuracy      frames with a meta-action label (>= `min_future_steps` future key frames at
                            prepare time; with the default 6, the same frames as planning)

Output folder (written under a temporary name and renamed when complete):
    metrics.json        flat, convention-named scalars + the full result dataclasses + timing
    predictions.jsonl   one line per driving frame: generated text, parsed meta action, waypoints
    report.md           the tables and the pictures
    pictures/           per pictured frame: 6 views tiled, BEV GT | prediction, 3D predicted voxels
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from occvla.atomic_write import dir_swapped_in, hidden_temp, write_file_atomic
from occvla.config_validation import check_bool_fields, non_negative_int, positive_int, require_enum
from occvla.constants import OCC_GRID_SHAPE
from occvla.data.dataset import DrivingDataset, collate_driving
from occvla.data.dataset_options import TextTask
from occvla.data.images import read_rgb
from occvla.data.occ3d import load_occ3d_label
from occvla.eval.collision_agents import collision_inputs
from occvla.eval.report import render_eval_report
from occvla.eval.results import (
    METRICS_FILE,
    PICTURES_DIR,
    PREDICTIONS_FILE,
    REPORT_FILE,
    EvalResults,
    FrameCounts,
)
from occvla.eval.trained_model import TrainedModel, dataset_config_for
from occvla.metrics import (
    CONVENTION_FRAME_SETS,
    CollisionConfig,
    CollisionConvention,
    CollisionMetric,
    MetaActionAccuracyMetric,
    OccupancyMetric,
    PlanningL2Metric,
    PlanningL2Result,
    QAAccuracyMetric,
    QAResult,
    upsample_to_grid,
)
from occvla.output_dir import check_replaceable, inside, output_lock, remove_stale_temps, write_marker
from occvla.viz.prediction import FramePrediction, render_prediction_bev
from occvla.viz.views import tile_views
from occvla.viz.voxels3d import render_voxels_3d

VIEWS_TILE_PX = 224  # each camera view in the tiled picture
COMMAND = "eval"  # the name in the output folder's marker and lock (occvla/output_dir.py)


@dataclass(frozen=True)
class EvalConfig:
    batch_size: int = 2
    max_frames: int = 0  # 0: every driving frame of the split
    max_questions: int = 0  # 0: every question; QA is skipped when the split has none
    qa_max_new_tokens: int = 8  # answers are one or two words of the closed vocabulary
    with_occupancy: bool = True
    num_pictures: int = 2  # frames pictured, spread evenly over the split
    # The collision check, and with it the agents checked (metrics/collision.py, collision_agents.py):
    # exact boxes (this project's), or the field's raster as UniAD or VAD draw it.
    collision_convention: CollisionConvention = CollisionConvention.EXACT
    collision_exclude: tuple[str, ...] = ()  # exact convention only: detection names left out
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("batch_size", "qa_max_new_tokens"):
            positive_int("EvalConfig", name, getattr(self, name))
        for name in ("max_frames", "max_questions", "num_pictures"):
            non_negative_int("EvalConfig", name, getattr(self, name))
        check_bool_fields(self)
        require_enum("EvalConfig", "collision_convention", self.collision_convention, CollisionConvention)
        if self.collision_convention.rasterised and self.collision_exclude:
            raise ValueError(f"EvalConfig.collision_exclude applies to the exact collision convention only; "
                             f"{self.collision_convention.value!r} fixes its classes")


def _chunks(indices: list[int], size: int) -> list[list[int]]:
    return [indices[i:i + size] for i in range(0, len(indices), size)]


def _picture_frames(num_frames: int, count: int) -> list[int]:
    if count == 0 or num_frames == 0:
        return []
    return sorted(set(np.linspace(0, num_frames - 1, min(count, num_frames)).round().astype(int).tolist()))


def _views_picture(dataset: DrivingDataset, record, path: Path) -> None:
    images = []
    for camera in record.cameras:
        image_path = dataset.nuscenes_dataroot / camera.path  # not `path`: that is where the picture goes
        rgb = read_rgb(image_path, f"{record.sample_token}: camera image {image_path}",
                       expected_wh=(camera.width, camera.height))
        images.append(np.asarray(Image.fromarray(rgb).resize((VIEWS_TILE_PX, VIEWS_TILE_PX))))
    tiled = tile_views(images, tuple(c.name for c in record.cameras))
    write_file_atomic(path, lambda tmp: Image.fromarray(tiled).save(tmp, format="PNG"),
                      tmp=hidden_temp(path, "partial", pid=False))


def _render_pictures(dataset, record, prediction_row: dict, label, pred_occ_XYZ, out_dir: Path) -> dict[str, str]:
    pictures_dir = out_dir / PICTURES_DIR
    pictures_dir.mkdir(exist_ok=True)
    stem = record.sample_token[:12]
    paths = {"views": inside(pictures_dir, pictures_dir / f"{stem}_views.png"),
             "bev": inside(pictures_dir, pictures_dir / f"{stem}_bev.png")}
    _views_picture(dataset, record, paths["views"])
    render_prediction_bev(
        FramePrediction(
            title=f"{record.scene_name} frame {record.frame_index} ({record.sample_token[:8]})",
            gt_occ_XYZ=label.semantics_XYZ,
            gt_mask_XYZ=label.mask_camera_XYZ,
            pred_occ_XYZ=pred_occ_XYZ,
            history_T2=np.asarray(record.ego_history)[np.asarray(record.history_valid)],
            future_T2=np.asarray(record.ego_future),
            future_valid_T=np.asarray(record.future_valid),
            predicted_T2=np.asarray(prediction_row["waypoints"]),
            gt_action=record.meta_action,
            predicted_action=prediction_row["action"],
            generated_text=prediction_row["text"],
        ),
        paths["bev"],
    )
    if pred_occ_XYZ is not None:
        voxels_path = inside(pictures_dir, pictures_dir / f"{stem}_voxels3d.png")
        paths["voxels3d"] = render_voxels_3d(pred_occ_XYZ, voxels_path,
                                             title=f"predicted occupancy, {record.scene_name} frame {record.frame_index}")
    return {kind: str(p.relative_to(out_dir)) for kind, p in paths.items()}


def _evaluate_driving(trained, split_dir, config, out_dir, predictions_file):
    model = trained.model
    device = next(model.parameters()).device
    # Every key frame's prompt: occupancy is scored on all of them, not only on the labelled ones.
    dataset_config = replace(dataset_config_for(model.config, (TextTask.COT,)), cot_on_every_frame=True)
    dataset = DrivingDataset(split_dir, dataset_config, trained.tokenizer)
    frames = list(range(len(dataset)))[: config.max_frames or None]
    pictured = set(_picture_frames(len(frames), config.num_pictures))
    l2, meta = PlanningL2Metric(sync=False), MetaActionAccuracyMetric(sync=False)
    collision = CollisionMetric(CollisionConfig(config.collision_convention), sync=False)
    occ_official, occ_grid = OccupancyMetric(sync=False), OccupancyMetric(sync=False)
    pictures, examples, predict_seconds, occupancy_frames = [], [], 0.0, 0
    for chunk in tqdm(_chunks(frames, config.batch_size), desc="eval driving frames", disable=not config.progress,
                      dynamic_ncols=True):
        batch = collate_driving([dataset[i] for i in chunk], dataset.pad_token_id).to(device)
        records = [dataset.record(dataset.items[i].frame) for i in chunk]
        t0 = time.perf_counter()
        pred = model.predict(batch.observation, with_occupancy=config.with_occupancy)
        predict_seconds += time.perf_counter() - t0
        targets = batch.targets
        l2.update(pred.waypoints_BT2, targets.ego_future_BT2, targets.future_valid_BT)
        agents = collision_inputs(records, config.collision_convention, config.collision_exclude)
        collision.update(pred.waypoints_BT2, targets.ego_future_BT2, targets.future_valid_BT, *agents.to(device))
        labelled = targets.meta_action_valid_B.tolist()
        if any(labelled):
            rows = [r for r, keep in enumerate(labelled) if keep]
            meta.update_from_actions([pred.meta_actions[r] for r in rows], targets.meta_velocity_B[rows],
                                     targets.meta_direction_B[rows], [pred.meta_action_parsed[r] for r in rows])
        # Full-resolution labels: for the official score and the pictures only.
        need_labels = pred.occupancy_BXYZ is not None or any(i in pictured for i in chunk)
        labels = [load_occ3d_label(dataset.occ3d_root / r.occ_path, ("semantics", "mask_camera"))
                  for r in records] if need_labels else []
        if pred.occupancy_BXYZ is not None:
            occ_grid.update(pred.occupancy_BXYZ, targets.occ_labels_BXYZ, targets.occ_mask_BXYZ)
            full_BXYZ = upsample_to_grid(pred.occupancy_BXYZ, OCC_GRID_SHAPE)
            gt_BXYZ = torch.from_numpy(np.stack([lab.semantics_XYZ for lab in labels]).astype(np.int64)).to(device)
            mask_BXYZ = torch.from_numpy(np.stack([lab.mask_camera_XYZ for lab in labels]).astype(bool)).to(device)
            occ_official.update(full_BXYZ, gt_BXYZ, mask_BXYZ)
            occupancy_frames += len(chunk)
        for row, (i, record) in enumerate(zip(chunk, records, strict=True)):
            entry = {
                "sample_token": record.sample_token,
                "text": pred.texts[row],
                "meta_action": {"velocity": pred.meta_actions[row].velocity.text,
                                "direction": pred.meta_actions[row].direction.text},
                "meta_action_parsed": bool(pred.meta_action_parsed[row]),
                "gt_meta_action": None if record.meta_action is None else {
                    "velocity": record.meta_action.velocity.text, "direction": record.meta_action.direction.text},
                "waypoints": pred.waypoints_BT2[row].cpu().tolist(),
                "gt_text": record.cot.target,
            }
            predictions_file.write(json.dumps(entry, allow_nan=False) + "\n")
            if i in pictured:
                examples.append({"sample_token": record.sample_token, "prompt": record.cot.prompt,
                                 "text": entry["text"], "gt_text": entry["gt_text"]})
                occ = None if pred.occupancy_BXYZ is None else pred.occupancy_BXYZ[row].cpu().numpy()
                pictures.append(_render_pictures(dataset, record, {**entry, "action": pred.meta_actions[row]},
                                                 labels[row], occ, out_dir))
    with_occ = config.with_occupancy and frames
    return dict(
        planning_l2=l2.compute(),
        collision=collision.compute(),
        meta_action=meta.compute(),
        occupancy=occ_official.compute() if with_occ else None,
        occupancy_model_grid=occ_grid.compute() if with_occ else None,
        occupancy_frames=occupancy_frames,
        num_frames=len(frames),
        seconds_per_frame=predict_seconds / max(len(frames), 1),
        pictures=pictures,
        examples=examples,
    )


def _evaluate_qa(trained: TrainedModel, split_dir: Path, config: EvalConfig) -> tuple[QAResult | None, int, int]:
    """(result, questions scored, frames they belong to)."""
    model = trained.model
    device = next(model.parameters()).device
    dataset = DrivingDataset(split_dir, dataset_config_for(model.config, (TextTask.QA,)), trained.tokenizer)
    questions = list(range(len(dataset)))[: config.max_questions or None]
    if not questions:
        return None, 0, 0
    metric = QAAccuracyMetric(sync=False)
    for chunk in tqdm(_chunks(questions, config.batch_size), desc="eval QA", disable=not config.progress,
                      dynamic_ncols=True):
        batch = collate_driving([dataset[i] for i in chunk], dataset.pad_token_id).to(device)
        pairs = [dataset.record(dataset.items[i].frame).qa[dataset.items[i].qa] for i in chunk]
        answers = model.predict(batch.observation, with_occupancy=False, max_new_tokens=config.qa_max_new_tokens).texts
        metric.update_from_pairs([a.strip() for a in answers], pairs)
    return metric.compute(), len(questions), len({dataset.items[i].frame for i in questions})


def _json_ready(value):
    if hasattr(value, "__dataclass_fields__"):
        return _json_ready(asdict(value))
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


def _planning_frame_sets(l2: PlanningL2Result) -> dict[str, dict]:
    """Per planning convention, which frames it scored and how many (the report's caption says the same)."""
    return {name: {"frame_set": s.value, "frames": l2.frames_in(s), "description": s.description}
            for name, s in CONVENTION_FRAME_SETS.items()}


def evaluate(trained: TrainedModel, split_dir: Path, out_dir: Path, config: EvalConfig = EvalConfig(),
             title: str = "OccVLA evaluation", overwrite: bool = False) -> EvalResults:
    """Score `trained` on the prepared split and write the output folder (see the module docstring), one
    writer at a time; `overwrite` replaces only an earlier eval's folder, never the split or the run."""
    split_dir, out_dir = Path(split_dir), Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out_dir, COMMAND):
        remove_stale_temps(out_dir)
        if out_dir.exists() and not overwrite:
            raise FileExistsError(f"{out_dir}: already exists (pass overwrite=True / --overwrite to replace it)")
        if out_dir.exists():
            check_replaceable(out_dir, COMMAND, {"--split": split_dir, "--checkpoint": trained.checkpoint})
        return _write_eval(trained, split_dir, out_dir, config, title)


def _write_eval(trained: TrainedModel, split_dir: Path, out_dir: Path, config: EvalConfig, title: str) -> EvalResults:
    # Built in .NAME.partial-PID; the previous eval (renamed .NAME.old-PID) stays whole until the new one is in.
    with dir_swapped_in(out_dir) as tmp:
        t0 = time.perf_counter()
        with torch.inference_mode(), open(tmp / PREDICTIONS_FILE, "w") as predictions_file:
            driving = _evaluate_driving(trained, split_dir, config, tmp, predictions_file)
            qa, num_questions, qa_frames = _evaluate_qa(trained, split_dir, config)
        counts = FrameCounts(driving=driving["num_frames"], occupancy=driving.pop("occupancy_frames"),
                             qa_frames=qa_frames, qa_questions=num_questions,
                             planning=driving["planning_l2"].num_frames,
                             planning_uniad=driving["planning_l2"].num_frames_uniad,
                             meta_action=driving["meta_action"].num_frames)
        results = EvalResults(qa=qa, num_questions=num_questions, frame_counts=counts,
                              seconds_total=time.perf_counter() - t0, **driving)
        metrics = {
            "split": str(split_dir),
            "checkpoint": str(trained.checkpoint),
            "step": trained.step,
            "num_frames": results.num_frames,
            "num_questions": results.num_questions,
            "frame_counts": asdict(results.frame_counts),
            "collision_convention": config.collision_convention.value,
            "planning_frame_sets": _planning_frame_sets(driving["planning_l2"]),
            "seconds_per_frame": results.seconds_per_frame,
            "seconds_total": results.seconds_total,
            "scalars": results.scalars(),
            "results": _json_ready({k: getattr(results, k) for k in (
                "planning_l2", "collision", "meta_action", "occupancy", "occupancy_model_grid", "qa")}),
            "pictures": results.pictures,
            "examples": results.examples,
        }
        (tmp / METRICS_FILE).write_text(json.dumps(metrics, indent=1, allow_nan=False))
        (tmp / REPORT_FILE).write_text(render_eval_report(results, trained, split_dir, title))
        write_marker(tmp, COMMAND)
    return results
