"""The layers of a Rerun recording, one function each, shared by `viz`, `predict`, `eval` and `drive`.

Entity tree (named as Rerun's nuScenes example names it; `world` is z up, metres):
    world                                        ViewCoordinates, the Occ3D classes (AnnotationContext)
    world/ego_vehicle                            Transform3D: the ego pose, world <- ego
    world/ego_vehicle/CAM_*                      Transform3D ego <- camera, Pinhole (calibrated), image
    world/ego_vehicle/LIDAR_TOP                  Transform3D ego <- lidar, Points3D (the key-frame sweep)
    world/ego_vehicle/occupancy/ground_truth/in_camera_mask       Boxes3D, label voxels the camera mask keeps
    world/ego_vehicle/occupancy/ground_truth/outside_camera_mask  Boxes3D, the rest (hide it: the mask)
    world/ego_vehicle/occupancy/predicted        Boxes3D, the decoded occupancy
    world/ego_vehicle/annotations                Boxes3D with class labels
    world/ego_vehicle/trajectory/{past,future_true,planned}       LineStrips3D
    text/{chain_of_thought,chain_of_thought_target,meta_action}   TextDocument
    metrics/<name>                               Scalars
Everything an ego frame holds is logged under world/ego_vehicle, so it follows the ego pose; a layer
a frame lacks is cleared, so the viewer never shows the previous frame's in its place.
Shape legend: X/Y/Z an occupancy grid, T horizon, N points / boxes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from occvla.constants import OCC_CLASS_NAMES, OCC_FREE_CLASS, OCC_RANGE_MAX_M, OCC_RANGE_MIN_M
from occvla.data.frame_types import CameraInfo
from occvla.viz.palette import OCC_CLASS_COLORS
from occvla.viz.rerun_recording import import_rerun
from occvla.viz.voxels3d import voxel_centres

WORLD = "world"
EGO = "world/ego_vehicle"
OCC_GT_IN_MASK = f"{EGO}/occupancy/ground_truth/in_camera_mask"
OCC_GT_OUTSIDE_MASK = f"{EGO}/occupancy/ground_truth/outside_camera_mask"
OCC_PREDICTED = f"{EGO}/occupancy/predicted"
LIDAR = f"{EGO}/LIDAR_TOP"
ANNOTATIONS = f"{EGO}/annotations"
TRAJECTORY = f"{EGO}/trajectory"
TEXT = "text"
METRICS = "metrics"
# Trajectories are drawn just above the road: the top of the Occ3D grid's lowest layer (z -1.0 .. -0.6 m).
TRAJECTORY_Z_M = -0.55
TRAJECTORY_COLORS = {"past": (255, 255, 255), "future_true": (0, 255, 255), "planned": (255, 165, 0)}
BOX_COLOR = (255, 255, 0)
LIDAR_POINT_RADIUS_M = 0.05
JPEG_QUALITY = 90  # for images that arrive as pixels (the closed loop's renders)


def camera_entity(name: str) -> str:
    return f"{EGO}/{name}"


def log_static(rec) -> None:
    """The world's axes and the Occ3D class names and colours (voxels carry class ids)."""
    rr = import_rerun()
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(WORLD, rr.AnnotationContext([rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in OCC_CLASS_COLORS[i]))
                                         for i, name in enumerate(OCC_CLASS_NAMES)]), static=True)


def _xyzw(rotation_wxyz: Sequence[float]) -> list[float]:
    w, x, y, z = rotation_wxyz
    return [x, y, z, w]


def log_ego_pose(rec, translation: Sequence[float], rotation_wxyz: Sequence[float]) -> None:
    rr = import_rerun()
    rec.log(EGO, rr.Transform3D(translation=list(translation), quaternion=rr.Quaternion(xyzw=_xyzw(rotation_wxyz))))


def yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def log_cameras(rec, cameras: Sequence[CameraInfo], images: Sequence[bytes | np.ndarray | None]) -> None:
    """Each camera as its calibrated pinhole (optical frame: x right, y down, z forward, Rerun's RDF)
    with its image: JPEG bytes as they are on disk, or (H, W, 3) uint8 pixels (compressed here)."""
    rr = import_rerun()
    for camera, image in zip(cameras, images, strict=True):
        path = camera_entity(camera.name)
        pose = np.asarray(camera.sensor_to_ego_44, dtype=np.float64)
        rec.log(path, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        rec.log(path, rr.Pinhole(image_from_camera=np.asarray(camera.intrinsic_33, dtype=np.float64),
                                 resolution=[camera.width, camera.height]))
        if image is None:
            rec.log(path, rr.Clear(recursive=False))
        elif isinstance(image, bytes):
            rec.log(path, rr.EncodedImage(contents=image, media_type="image/jpeg"))
        else:
            rec.log(path, rr.Image(np.asarray(image, dtype=np.uint8)).compress(jpeg_quality=JPEG_QUALITY))


def log_lidar(rec, points_N3: np.ndarray | None, lidar_to_ego: tuple[Sequence[float], Sequence[float]] | None) -> None:
    """The sweep in the lidar frame under its calibration (translation, rotation w x y z); None: cleared."""
    rr = import_rerun()
    if points_N3 is None or lidar_to_ego is None:
        rec.log(LIDAR, rr.Clear(recursive=False))
        return
    translation, rotation_wxyz = lidar_to_ego
    rec.log(LIDAR, rr.Transform3D(translation=list(translation), quaternion=rr.Quaternion(xyzw=_xyzw(rotation_wxyz))))
    rec.log(LIDAR, rr.Points3D(np.asarray(points_N3, dtype=np.float32), radii=LIDAR_POINT_RADIUS_M))


def _voxels(rec, path: str, occ_XYZ: np.ndarray | None) -> int:
    rr = import_rerun()
    if occ_XYZ is None:
        rec.log(path, rr.Clear(recursive=False))
        return 0
    centres, classes = voxel_centres(occ_XYZ)
    voxel_m = (np.asarray(OCC_RANGE_MAX_M) - np.asarray(OCC_RANGE_MIN_M)) / np.asarray(occ_XYZ.shape)
    # show_labels off: the class names (from the AnnotationContext) would otherwise be drawn on every voxel,
    # thousands of label plates that cover the whole 3D view
    rec.log(path, rr.Boxes3D(centers=centres.astype(np.float32), half_sizes=[(voxel_m / 2).tolist()],
                             class_ids=classes.astype(np.uint16), fill_mode="solid", show_labels=False))
    return len(classes)


def log_occupancy(rec, gt_XYZ: np.ndarray | None, camera_mask_XYZ: np.ndarray | None,
                  predicted_XYZ: np.ndarray | None) -> dict[str, int]:
    """The label's voxels split by the camera mask (all in `in_camera_mask` when there is no mask) and
    the prediction at its own grid; returns the voxel count of each entity."""
    in_mask = outside = None
    if gt_XYZ is not None:
        mask = np.ones(gt_XYZ.shape, dtype=bool) if camera_mask_XYZ is None else np.asarray(camera_mask_XYZ, dtype=bool)
        in_mask = np.where(mask, gt_XYZ, OCC_FREE_CLASS)
        outside = np.where(mask, OCC_FREE_CLASS, gt_XYZ)
    return {OCC_GT_IN_MASK: _voxels(rec, OCC_GT_IN_MASK, in_mask),
            OCC_GT_OUTSIDE_MASK: _voxels(rec, OCC_GT_OUTSIDE_MASK, outside),
            OCC_PREDICTED: _voxels(rec, OCC_PREDICTED, predicted_XYZ)}


def log_boxes(rec, path: str, centers_N3, sizes_N3, yaws_N, labels: Sequence[str]) -> None:
    """Oriented boxes (yaw about z) with a text label each; an empty list clears the entity."""
    rr = import_rerun()
    if len(labels) == 0:
        rec.log(path, rr.Clear(recursive=False))
        return
    rec.log(path, rr.Boxes3D(centers=np.asarray(centers_N3, dtype=np.float32), sizes=np.asarray(sizes_N3, dtype=np.float32),
                             quaternions=[rr.Quaternion(xyzw=_xyzw(yaw_wxyz(float(y)))) for y in yaws_N],
                             labels=list(labels), colors=BOX_COLOR, show_labels=False))


def log_trajectory(rec, name: str, points_T2: np.ndarray | None, z_m: float = TRAJECTORY_Z_M, parent: str = TRAJECTORY) -> None:
    """A polyline at height `z_m` (its x, y in the parent's frame); None or under 2 points: cleared."""
    rr = import_rerun()
    path = f"{parent}/{name}"
    if points_T2 is None or len(points_T2) < 2:
        rec.log(path, rr.Clear(recursive=False))
        return
    xy = np.asarray(points_T2, dtype=np.float32)
    strip = np.concatenate([xy, np.full((len(xy), 1), z_m, dtype=np.float32)], axis=1)
    rec.log(path, rr.LineStrips3D([strip], colors=TRAJECTORY_COLORS.get(name, (255, 255, 255)), radii=0.15, labels=[name]))


def log_text(rec, name: str, text: str | None) -> None:
    rr = import_rerun()
    if text is None:
        rec.log(f"{TEXT}/{name}", rr.Clear(recursive=False))
    else:
        rec.log(f"{TEXT}/{name}", rr.TextDocument(text))


def log_metrics(rec, metrics: dict[str, float | None]) -> None:
    """One scalar series per metric; a metric a frame does not score (None, non-finite) is left out."""
    rr = import_rerun()
    for name, value in metrics.items():
        if value is not None and math.isfinite(value):
            rec.log(f"{METRICS}/{name}", rr.Scalars(float(value)))
