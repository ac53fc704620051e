"""One-frame inference: a prepared frame, or 6 camera images + an ego-state JSON -> the prediction JSON
(schema: `predict_schema.json` beside this file) and, when asked, the decoded occupancy as an
Occ3D-format labels.npz with pictures.

Ego-state JSON (the ego frame of the current key frame: x forward, y left, metres, seconds):
    {"ego_history": [[x, y] x 4],          # t = -2.0, -1.5, -1.0, -0.5 s, oldest first
     "velocity": [vx, vy], "acceleration": [ax, ay],
     "past_meta_action": {"velocity": "maintain speed", "direction": "go straight"}}   # optional
Without `past_meta_action` the prompt's past action is labelled from the history by the same
labeller `prepare` uses, so both inputs give the model the same prompt for the same frame.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from occvla.atomic_write import unique_temp, write_bytes_atomic
from occvla.constants import (
    CAMERA_NAMES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    KEYFRAME_DT_S,
    OCC_FREE_CLASS,
    OCC_GRID_SHAPE,
)
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.data.batch import Observation
from occvla.data.cot import cot_prompt
from occvla.data.dataset import DrivingDataset, collate_driving
from occvla.data.dataset_options import TextTask
from occvla.data.errors import DataFormatError
from occvla.data.labeller import LabellerConfig, label_past_meta_action
from occvla.data.processor import DrivingProcessor, normalize_views, pad_prompts
from occvla.eval.trained_model import TrainedModel, dataset_config_for
from occvla.metrics import upsample_to_grid
from occvla.viz.prediction import FramePrediction, render_prediction_bev
from occvla.viz.voxels3d import render_voxels_3d

PREDICTION_FORMAT = "occvla-prediction-v1"
SCHEMA_FILE = "predict_schema.json"
PREDICTION_FILE = "prediction.json"
OCC_LABELS_FILE = "labels.npz"
# Ego-state bounds: far beyond any car (nuScenes ego speeds stay under 20 m/s) and far inside what the
# planning head's float32 arithmetic carries (a velocity of 1e300 m/s became inf, then NaN waypoints).
MAX_EGO_SPEED_MPS = 100.0
MAX_EGO_ACCELERATION_MPS2 = 100.0
MAX_EGO_HISTORY_DISTANCE_M = 1000.0  # 2 s of history at MAX_EGO_SPEED_MPS is 200 m
_VELOCITY_BY_TEXT = {v.text: v for v in VelocityAction}
_DIRECTION_BY_TEXT = {d.text: d for d in DirectionAction}


def prediction_schema() -> dict:
    return json.loads(resources.files("occvla.eval").joinpath(SCHEMA_FILE).read_text())


@dataclass(frozen=True)
class EgoState:
    history_T2: tuple[tuple[float, float], ...]
    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    past_meta_action: MetaAction


class PredictionError(ValueError):
    """The model's output for these inputs is unusable (e.g. non-finite waypoints); nothing is written."""


def _pair(value, where: str, max_norm: float, unit: str) -> tuple[float, float]:
    numbers = isinstance(value, list) and len(value) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)  # true / false are no numbers
    if not numbers:
        raise DataFormatError(f"{where}: expected [x, y] numbers, got {value!r}")
    if not all(isinstance(v, int) or math.isfinite(v) for v in value):
        raise DataFormatError(f"{where}: non-finite value in {value!r}")
    # abs() first: an integer of 400 digits is finite, but float() of it overflows.
    if not all(abs(v) <= max_norm for v in value) or math.hypot(*(float(v) for v in value)) > max_norm:
        raise DataFormatError(f"{where}: {value!r} is longer than {max_norm:g} {unit}, beyond any driving ego")
    return float(value[0]), float(value[1])


def read_ego_state(path: Path) -> EgoState:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise DataFormatError(f"{path}: ego-state JSON is missing") from exc
    except OSError as exc:
        raise DataFormatError(f"{path}: ego-state JSON is unreadable ({exc})") from exc
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of over 4300 digits
        raise DataFormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected an object with ego_history, velocity, acceleration")
    missing = [k for k in ("ego_history", "velocity", "acceleration") if k not in data]
    if missing:
        raise DataFormatError(f"{path}: missing field(s) {missing}")
    history = data["ego_history"]
    if not isinstance(history, list) or len(history) != HISTORY_STEPS:
        raise DataFormatError(f"{path}: ego_history must hold {HISTORY_STEPS} [x, y] points, oldest first")
    history_T2 = tuple(_pair(p, f"{path}: ego_history[{i}]", MAX_EGO_HISTORY_DISTANCE_M, "m")
                       for i, p in enumerate(history))
    velocity = _pair(data["velocity"], f"{path}: velocity", MAX_EGO_SPEED_MPS, "m/s")
    acceleration = _pair(data["acceleration"], f"{path}: acceleration", MAX_EGO_ACCELERATION_MPS2, "m/s^2")
    past = data.get("past_meta_action")
    if past is None:
        action = label_past_meta_action(np.asarray(history_T2), np.asarray(velocity), LabellerConfig())
    else:
        words = (past.get("velocity"), past.get("direction")) if isinstance(past, dict) else (None, None)
        if not all(isinstance(w, str) for w in words) or words[0] not in _VELOCITY_BY_TEXT \
                or words[1] not in _DIRECTION_BY_TEXT:
            raise DataFormatError(f"{path}: past_meta_action must be {{'velocity': one of {list(_VELOCITY_BY_TEXT)}, "
                                  f"'direction': one of {list(_DIRECTION_BY_TEXT)}}}, got {past!r}")
        action = MetaAction(_VELOCITY_BY_TEXT[past["velocity"]], _DIRECTION_BY_TEXT[past["direction"]])
    return EgoState(history_T2, velocity, acceleration, action)


@dataclass(frozen=True)
class FrameQuery:
    """What `predict_frame` runs: the model's inputs for one frame (no label of any kind) and the
    prompt text they encode (reported in the prediction JSON)."""

    observation: Observation  # batch of 1, on the CPU
    prompt: str


def processor_for(trained: TrainedModel) -> DrivingProcessor:
    """The processor of the trained model's geometry: the one the dataset of `dataset_config_for` uses."""
    backbone = trained.config.backbone
    return DrivingProcessor(trained.tokenizer, backbone.image_size, backbone.num_image_tokens,
                            backbone.max_sequence_length)


def query_from_images(trained: TrainedModel, images: dict[str, Path], ego: EgoState) -> FrameQuery:
    """The Observation of 6 camera images and an ego state; the prompt is the CoT prompt of its past action."""
    if sorted(images) != sorted(CAMERA_NAMES):
        raise ValueError(f"need one image per camera {CAMERA_NAMES}, got {sorted(images)}")
    processor = processor_for(trained)
    views_VHWC = np.concatenate([processor.load_views([images[name]], f"--images {name}") for name in CAMERA_NAMES])
    images_VCHW = normalize_views(views_VHWC)  # as DrivingDataset does: the same JPEG gives the same tensor
    prompt = cot_prompt(ego.past_meta_action)
    prompt_ids_BP, prompt_mask_BP = pad_prompts([processor.encode_prompt(prompt, where="--ego-state prompt")],
                                                processor.pad_token_id)
    observation = Observation(
        images_BVCHW=images_VCHW[None],
        prompt_ids_BP=prompt_ids_BP,
        prompt_mask_BP=prompt_mask_BP,
        ego_history_BT2=torch.tensor([ego.history_T2], dtype=torch.float32),
        history_valid_BT=torch.ones(1, HISTORY_STEPS, dtype=torch.bool),  # the ego state gives all 4 points
        velocity_B2=torch.tensor([ego.velocity], dtype=torch.float32),
        acceleration_B2=torch.tensor([ego.acceleration], dtype=torch.float32),
    )
    return FrameQuery(observation, prompt)


def query_from_split(dataset: DrivingDataset, index: int) -> FrameQuery:
    """Item `index` of a prepared split's dataset, its labels left out."""
    sample = dataset[index]
    return FrameQuery(collate_driving([sample], dataset.pad_token_id).observation, sample.prompt_text)


def frame_dataset(trained: TrainedModel, split_dir: Path) -> DrivingDataset:
    """One CoT item per key frame of the split (labelled or not: a prompt needs no label)."""
    config = replace(dataset_config_for(trained.config, (TextTask.COT,)), cot_on_every_frame=True)
    return DrivingDataset(split_dir, config, trained.tokenizer)


def write_occ3d_npz(path: Path, semantics_XYZ: np.ndarray) -> Path:
    """An Occ3D-format label (uint8 semantics + masks, (200, 200, 16)); masks are all 1: a prediction
    covers every voxel. Written atomically."""
    if semantics_XYZ.shape != OCC_GRID_SHAPE:
        raise ValueError(f"semantics must have the Occ3D shape {OCC_GRID_SHAPE}, got {semantics_XYZ.shape}")
    ones = np.ones(OCC_GRID_SHAPE, dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, semantics=semantics_XYZ.astype(np.uint8), mask_lidar=ones, mask_camera=ones)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buffer.getvalue(), tmp=unique_temp(path, ".partial"))
    return path


def predict_frame(trained: TrainedModel, query: FrameQuery, with_occupancy: bool, out_dir: Path | None,
                  source: dict, gt: dict | None = None) -> dict:
    """Run the model on one frame's inputs; returns the prediction JSON (and writes occupancy files to
    `out_dir`). `gt` (prepared frames only): occupancy label/mask, future and meta action drawn beside
    the prediction (pictures only: the model never sees them)."""
    device = next(trained.model.parameters()).device
    observation = query.observation.to(device)
    t0 = time.perf_counter()
    with torch.inference_mode():
        pred = trained.model.predict(observation, with_occupancy=with_occupancy)
    predict_s = time.perf_counter() - t0
    action, waypoints = pred.meta_actions[0], pred.waypoints_BT2[0].cpu().tolist()
    if not np.all(np.isfinite(waypoints)):
        # Non-finite weights are refused when the checkpoint loads (checkpoint_weights): the inputs remain.
        raise PredictionError(f"{source}: the planning head's waypoints are not finite ({waypoints}); its weights "
                              "are finite, so the inputs (ego state, images) lie outside what the model can take")
    result = {
        "format": PREDICTION_FORMAT,
        "source": source,
        "checkpoint": str(trained.checkpoint),
        "step": trained.step,
        "prompt": query.prompt,
        "text": pred.texts[0],
        "meta_action": {"velocity": action.velocity.text, "direction": action.direction.text,
                        "parsed": bool(pred.meta_action_parsed[0])},
        "waypoints": waypoints,
        "waypoint_times_s": [KEYFRAME_DT_S * (i + 1) for i in range(FUTURE_STEPS)],
        "timing": {"predict_s": predict_s, "with_occupancy": with_occupancy},
        "occupancy": None,
    }
    if with_occupancy:
        if out_dir is None:
            raise ValueError("--occupancy needs --out DIR for the labels.npz and its pictures")
        occ_XYZ = pred.occupancy_BXYZ[0].cpu()
        full_XYZ = upsample_to_grid(occ_XYZ[None], OCC_GRID_SHAPE)[0].numpy().astype(np.uint8)
        npz = write_occ3d_npz(Path(out_dir) / OCC_LABELS_FILE, full_XYZ)
        gt = gt or {}
        bev = render_prediction_bev(FramePrediction(
            title=f"prediction ({source.get('sample_token', 'images')})",
            gt_occ_XYZ=gt.get("occ_XYZ"), gt_mask_XYZ=gt.get("mask_XYZ"), pred_occ_XYZ=occ_XYZ.numpy(),
            history_T2=np.asarray(query.observation.ego_history_BT2[0])[np.asarray(query.observation.history_valid_BT[0])],
            future_T2=gt.get("future_T2"),
            future_valid_T=gt.get("future_valid_T"), predicted_T2=np.asarray(waypoints),
            gt_action=gt.get("action"), predicted_action=action, generated_text=pred.texts[0],
        ), Path(out_dir) / "occupancy_bev.png")
        voxels = render_voxels_3d(full_XYZ, Path(out_dir) / "occupancy_3d.png")
        result["occupancy"] = {
            "labels_npz": str(npz),
            "grid_xyz": list(OCC_GRID_SHAPE),
            "model_grid_xyz": list(occ_XYZ.shape),
            "occupied_voxels": int((full_XYZ != OCC_FREE_CLASS).sum()),
            "pictures": {"bev": str(bev), "voxels3d": str(voxels)},
        }
    return result

