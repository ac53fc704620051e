"""A Rerun recording of prepared frames (`occvla viz / predict / eval --rerun FILE.rrd`): each frame's six
calibrated cameras with their images, its lidar sweep, its Occ3D label split by the camera mask, its
annotations, the ego's past and true future, and (given a prediction) the planned trajectory, the
predicted occupancy, the generated chain of thought, both meta actions and the frame's metrics.

Each scene has its own time line, named after the scene and stamped with the records' timestamps (the
viewer's time-line menu picks a scene); `frame` is a sequence time line over the frames as logged.
The entity tree is rerun_layers'.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.constants import PLANNING_HORIZON_WAYPOINTS
from occvla.data.errors import DataFormatError
from occvla.data.file_kind import not_a_regular_file
from occvla.data.occ3d import load_occ3d_label
from occvla.data.records import FrameRecord, SplitIndex, read_index, read_record
from occvla.viz import rerun_layers as layers
from occvla.viz.rerun_blueprint import ego_eye, recording_blueprint
from occvla.viz.rerun_recording import import_rerun, rerun_recording
from occvla.viz.sample_poses import SamplePose, read_sample_poses

LIDAR_FLOATS_PER_POINT = 5  # nuScenes .pcd.bin: x, y, z (lidar frame), intensity, ring
FRAME_TIMELINE = "frame"
SPLIT_TEXTS = ("meta_action", "chain_of_thought", "chain_of_thought_target")  # the text/* documents, top to bottom


@dataclass(frozen=True)
class PredictedFrame:
    """What a model said about one frame (ego frame, metres)."""

    text: str  # the generated chain of thought
    meta_action: str  # "velocity, direction" as the meta-action texts read
    waypoints_T2: np.ndarray
    occupancy_XYZ: np.ndarray | None = None  # class ids at any grid resolution; None: not decoded


def action_text(action) -> str | None:
    """A MetaAction (or a {"velocity", "direction"} dict of its texts) as one phrase."""
    if action is None:
        return None
    if isinstance(action, dict):
        return f"{action['velocity']}, {action['direction']}"
    return f"{action.velocity.text}, {action.direction.text}"


def frame_metrics(record: FrameRecord, predicted: PredictedFrame | None) -> dict[str, float | None]:
    """Per-frame numbers: the ego's speed, and with a prediction the planning L2 at each horizon (where
    the true waypoint exists) and whether the meta action matches the label (1 / 0; None unlabelled)."""
    metrics: dict[str, float | None] = {"ego_speed_mps": float(np.hypot(*record.velocity))}
    if predicted is None:
        return metrics
    error_T = np.linalg.norm(np.asarray(predicted.waypoints_T2) - np.asarray(record.ego_future), axis=1)
    for horizon, waypoint in PLANNING_HORIZON_WAYPOINTS.items():
        metrics[f"l2_at_{horizon}_m"] = float(error_T[waypoint - 1]) if record.future_valid[waypoint - 1] else None
    true_action = action_text(record.meta_action)
    metrics["meta_action_correct"] = None if true_action is None else float(predicted.meta_action == true_action)
    return metrics


def _read_bytes(path: Path, what: str) -> bytes:
    problem = not_a_regular_file(path)
    if problem is not None:
        raise DataFormatError(f"{path}: {what} {problem}")
    return path.read_bytes()


def read_lidar_points(path: Path) -> np.ndarray:
    """(N, 3) x, y, z of a nuScenes .pcd.bin sweep, in the lidar frame."""
    raw = _read_bytes(path, "LIDAR_TOP sweep")
    if len(raw) % (4 * LIDAR_FLOATS_PER_POINT):
        raise DataFormatError(f"{path}: {len(raw)} bytes is not a whole number of {LIDAR_FLOATS_PER_POINT}-float points")
    return np.frombuffer(raw, dtype=np.float32).reshape(-1, LIDAR_FLOATS_PER_POINT)[:, :3]


def log_prepared_frame(rec, index: SplitIndex, record: FrameRecord, pose: SamplePose,
                       predicted: PredictedFrame | None = None, step: int = 0) -> dict[str, int]:
    """Log one frame at its timestamp on its scene's time line; returns the voxel count per entity."""
    dataroot = Path(index.nuscenes_dataroot)
    rec.set_time(record.scene_name, timestamp=np.datetime64(record.timestamp_us, "us"))
    rec.set_time(FRAME_TIMELINE, sequence=step)
    layers.log_ego_pose(rec, pose.ego.translation, pose.ego.rotation_wxyz)
    layers.log_cameras(rec, record.cameras, [_read_bytes(dataroot / c.path, f"{record.sample_token}: {c.name} image")
                                             for c in record.cameras])
    layers.log_lidar(rec, read_lidar_points(dataroot / pose.lidar_path),
                     (pose.lidar_to_ego.translation, pose.lidar_to_ego.rotation_wxyz))
    label = load_occ3d_label(Path(index.occ3d_root) / record.occ_path, ("semantics", "mask_camera"))
    counts = layers.log_occupancy(rec, label.semantics_XYZ, label.mask_camera_XYZ,
                                  None if predicted is None else predicted.occupancy_XYZ)
    objects = record.objects
    layers.log_boxes(rec, layers.ANNOTATIONS, [o.center_xyz for o in objects], [o.size_lwh for o in objects],
                     [o.yaw for o in objects], [o.detection_name or o.category for o in objects])
    origin = np.zeros((1, 2))
    past = np.asarray(record.ego_history)[np.asarray(record.history_valid)]
    future = np.asarray(record.ego_future)[np.asarray(record.future_valid)]
    layers.log_trajectory(rec, "past", np.concatenate([past, origin]))
    layers.log_trajectory(rec, "future_true", np.concatenate([origin, future]))
    layers.log_trajectory(rec, "planned", None if predicted is None else np.concatenate([origin, predicted.waypoints_T2]))
    true_action = action_text(record.meta_action)
    lines = [] if predicted is None else [f"predicted: {predicted.meta_action}"]
    lines.append(f"true: {true_action or '(unlabelled: too little future)'}")
    layers.log_text(rec, "meta_action", "\n".join(lines))
    layers.log_text(rec, "chain_of_thought", None if predicted is None else predicted.text)
    layers.log_text(rec, "chain_of_thought_target", record.cot.target or None)
    layers.log_metrics(rec, frame_metrics(record, predicted))
    return counts


def scene_tokens(index: SplitIndex, scene_name: str) -> list[str]:
    tokens = [e.sample_token for e in index.entries if e.scene_name == scene_name]
    if not tokens:
        scenes = sorted({e.scene_name for e in index.entries})
        raise ValueError(f"--scene {scene_name!r} is not a scene of the split (it has {scenes[:5]}"
                         f"{' ...' if len(scenes) > 5 else ''})")
    return tokens


def write_split_recording(split_dir: Path, tokens: Sequence[str], path: Path, recording_name: str,
                          predictions: dict[str, PredictedFrame] | None = None) -> Path:
    """The recording of `tokens` (frames of the split, logged in scene then frame order) at `path`, its
    default layout's 3D eye behind the first frame's ego (label voxels outside the camera mask hidden
    there: they would cover the ones the cameras see)."""
    import_rerun()  # refused before any file is read
    index = read_index(split_dir)
    records = sorted((read_record(split_dir, t) for t in tokens), key=lambda r: (r.scene_name, r.frame_index))
    poses = read_sample_poses(Path(index.nuscenes_dataroot), index.nuscenes_version, {r.sample_token for r in records})
    predictions = predictions or {}
    first = poses[records[0].sample_token].ego
    blueprint = recording_blueprint([c.name for c in records[0].cameras], SPLIT_TEXTS,
                                    eye=ego_eye(first.translation, first.rotation_wxyz), hidden=[layers.OCC_GT_OUTSIDE_MASK])
    with rerun_recording(path, recording_name, blueprint) as rec:
        layers.log_static(rec)
        for step, record in enumerate(records):
            log_prepared_frame(rec, index, record, poses[record.sample_token], predictions.get(record.sample_token), step)
    return Path(path)
