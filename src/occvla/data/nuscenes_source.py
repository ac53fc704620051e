"""Reading a nuScenes dataroot (real v1.0-trainval / v1.0-mini or the synthetic v1.0-synth) with the
devkit: scenes as key-frame sequences, ego poses, camera calibration and annotated boxes.

The ego pose of a key frame is the one of its LIDAR_TOP sample_data (the key frame's reference
sensor in nuScenes). Boxes are returned in that ego frame (x forward, y left, z up).

Every field read here is checked where it is read: a missing or ill-typed field, or a token that points
at no record, is a BadFrameError naming the table file, the record's token and the field (so
`--skip-bad` can skip the frame). Non-finite numbers pass through: the callers decide (an ego pose's
are refused for the frames whose window holds it, a box's drop the box).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.constants import CAMERA_NAMES
from occvla.core.geometry import global_to_ego, quaternion_to_matrix, wrap_angle, yaw_of_matrix
from occvla.data.devkit import NuScenes, category_to_detection_name
from occvla.data.errors import BadFrameError, DataFormatError
from occvla.data.trajectory import EgoPose

# The 13 tables the devkit's NuScenes class loads (nuscenes-devkit 1.2.0, NuScenes.table_names).
NUSCENES_TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
REFERENCE_SENSOR = "LIDAR_TOP"
_SHOWN_VALUE_CHARS = 80  # a bad value is quoted in the error up to this length


@dataclass(frozen=True)
class CameraInfo:
    name: str
    path: str  # relative to the dataroot (sample_data.filename)
    width: int
    height: int
    intrinsic_33: tuple[tuple[float, ...], ...]
    sensor_to_ego_44: tuple[tuple[float, ...], ...]  # camera frame -> ego frame of this camera's capture


@dataclass(frozen=True)
class ObjectBox:
    """An annotated agent in the key frame's ego frame."""

    instance_token: str
    category: str  # nuScenes category name, e.g. "vehicle.car"
    detection_name: str | None  # nuScenes detection class (car, pedestrian, ...) or None
    attributes: tuple[str, ...]  # e.g. ("vehicle.moving",)
    center_xyz: tuple[float, float, float]
    size_lwh: tuple[float, float, float]  # length (x), width (y), height (z) in the box frame
    yaw: float  # radians, ego frame
    velocity_xy: tuple[float, float]  # m/s, ego frame; NaN where the devkit cannot estimate it
    num_lidar_pts: int
    visibility: int  # nuScenes visibility token: 1 (0-40 % visible in the images) .. 4 (80-100 %); 0 unknown


def check_tables(dataroot: Path, version: str) -> Path:
    """Every table file is present (cheap: the tables are parsed once, by the devkit)."""
    table_root = Path(dataroot) / version
    if not table_root.is_dir():
        raise DataFormatError(f"{table_root}: nuScenes version folder is missing (dataroot {dataroot})")
    missing = [name for name in NUSCENES_TABLES if not (table_root / f"{name}.json").is_file()]
    if missing:
        raise DataFormatError(
            f"{table_root}: nuScenes dataroot is missing table(s) {', '.join(f'{m}.json' for m in missing)}"
        )
    return table_root


def _find_bad_table(table_root: Path) -> str:
    """Only after the devkit failed: re-read the tables one by one to name the broken one."""
    for name in NUSCENES_TABLES:
        path = table_root / f"{name}.json"
        try:
            content = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return f"{path}: nuScenes table is not valid JSON ({exc})"
        if not isinstance(content, list):
            return f"{path}: nuScenes table must be a JSON list of records"
    return f"{table_root}: the nuScenes tables do not load"


def open_nuscenes(dataroot: Path, version: str) -> NuScenes:
    table_root = check_tables(dataroot, version)
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, AttributeError) as exc:
        raise DataFormatError(f"{_find_bad_table(table_root)} ({type(exc).__name__}: {exc})") from exc
    except KeyError as exc:
        raise DataFormatError(f"{table_root}: the devkit cannot index the tables: a record lacks field {exc}, "
                              f"or a record points at token {exc}, which no table holds") from exc
    except Exception as exc:  # the devkit's own checks raise a bare Exception (e.g. a map without log_tokens)
        raise DataFormatError(f"{table_root}: the nuScenes devkit cannot load the tables "
                              f"({type(exc).__name__}: {exc})") from exc


# --- checked field access ----------------------------------------------------------------------


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= _SHOWN_VALUE_CHARS else text[:_SHOWN_VALUE_CHARS] + "..."


def _where(nusc: NuScenes, table: str, record: dict) -> str:
    return f"{nusc.table_root}/{table}.json record {_shown(record.get('token'))}"


def _get(nusc: NuScenes, table: str, token, holder: str, key: str) -> dict:
    """The `table` record `token`; a dangling token names the record and field holding it (`holder`)."""
    try:
        return nusc.get(table, token)
    except (KeyError, TypeError):  # TypeError: a token that is no string (unhashable)
        raise BadFrameError(key, f"{holder} points at {table} {_shown(token)}, which "
                                 f"{nusc.table_root}/{table}.json does not hold") from None


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _numbers(nusc: NuScenes, table: str, record: dict, name: str, count: int, key: str) -> tuple[float, ...]:
    value = record.get(name)
    if not (isinstance(value, list) and len(value) == count and all(_is_number(v) for v in value)):
        raise BadFrameError(key, f"{_where(nusc, table, record)} field {name!r} must be a list of {count} numbers, "
                                 f"got {_shown(value)}")
    return tuple(float(v) for v in value)


def _integer(nusc: NuScenes, table: str, record: dict, name: str, key: str, low: int = 0) -> int:
    value = record.get(name)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise BadFrameError(key, f"{_where(nusc, table, record)} field {name!r} must be an integer >= {low}, "
                                 f"got {_shown(value)}")
    return value


def _string(nusc: NuScenes, table: str, record: dict, name: str, key: str, allow_empty: bool = False) -> str:
    value = record.get(name)
    if not isinstance(value, str) or not (value or allow_empty):
        raise BadFrameError(key, f"{_where(nusc, table, record)} field {name!r} must be a "
                                 f"{'' if allow_empty else 'non-empty '}string, got {_shown(value)}")
    return value


# --- scenes, poses, sensors, boxes --------------------------------------------------------------


def scene_by_name(nusc: NuScenes) -> dict[str, dict]:
    scenes = {}
    for scene in nusc.scene:
        name = scene.get("name")
        if not isinstance(name, str) or not name:
            raise DataFormatError(f"{_where(nusc, 'scene', scene)} field 'name' must be a non-empty string, "
                                  f"got {_shown(name)}")
        scenes[name] = scene
    return scenes


def scene_samples(nusc: NuScenes, scene: dict) -> list[dict]:
    """The scene's key frames in time order (following sample.next from first_sample_token)."""
    key = f"scene:{scene['name']}"
    samples, seen = [], set()
    holder = f"{_where(nusc, 'scene', scene)} field 'first_sample_token'"
    token = _string(nusc, "scene", scene, "first_sample_token", key)
    while token:
        if token in seen:
            raise BadFrameError(key, f"{holder} leads back to sample {token!r}: the scene's sample.next chain is a loop")
        seen.add(token)
        sample = _get(nusc, "sample", token, holder, key)
        samples.append(sample)
        holder = f"{_where(nusc, 'sample', sample)} field 'next'"
        token = _string(nusc, "sample", sample, "next", key, allow_empty=True)
    return samples


def _sample_data(nusc: NuScenes, sample: dict, channel: str) -> dict:
    token = sample["data"].get(channel)
    if token is None:
        raise BadFrameError(sample["token"], f"sample has no {channel} sample_data")
    return nusc.get("sample_data", token)


def sample_ego_pose(nusc: NuScenes, sample: dict) -> EgoPose:
    key = sample["token"]
    data = _sample_data(nusc, sample, REFERENCE_SENSOR)
    pose = _get(nusc, "ego_pose", data.get("ego_pose_token"),
                f"{_where(nusc, 'sample_data', data)} field 'ego_pose_token'", key)
    return EgoPose(
        token=pose["token"],
        timestamp_us=_integer(nusc, "ego_pose", pose, "timestamp", key),
        translation=_numbers(nusc, "ego_pose", pose, "translation", 3, key),
        rotation_wxyz=_numbers(nusc, "ego_pose", pose, "rotation", 4, key),
    )


def sample_lidar_top_xyz(nusc: NuScenes, sample: dict) -> tuple[float, float, float]:
    """The key frame's LIDAR_TOP position in the ego frame (its calibrated_sensor translation)."""
    data = _sample_data(nusc, sample, REFERENCE_SENSOR)
    calib = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
    translation = calib.get("translation")
    xyz = _numbers(nusc, "calibrated_sensor", calib, "translation", 3, sample["token"])
    if not all(math.isfinite(v) for v in xyz):
        raise BadFrameError(sample["token"], f"{REFERENCE_SENSOR} calibrated_sensor translation {translation!r} "
                                             "is not 3 finite numbers")
    return xyz


def _rotation(nusc: NuScenes, table: str, record: dict, key: str) -> np.ndarray:
    """The record's rotation quaternion as a matrix; all NaN where it holds a non-finite number."""
    wxyz = _numbers(nusc, table, record, "rotation", 4, key)
    if not all(math.isfinite(v) for v in wxyz):
        return np.full((3, 3), np.nan)
    try:
        return quaternion_to_matrix(wxyz)
    except ValueError as exc:  # the zero quaternion
        raise BadFrameError(key, f"{_where(nusc, table, record)} field 'rotation': {exc}") from None


def _intrinsic(nusc: NuScenes, calib: dict, camera: str, key: str) -> np.ndarray:
    value = calib.get("camera_intrinsic")
    rows_ok = isinstance(value, list) and len(value) == 3 and all(
        isinstance(row, list) and len(row) == 3 and all(_is_number(v) for v in row) for row in value)
    intrinsic = np.asarray(value, dtype=np.float64) if rows_ok else None
    if intrinsic is None or not np.all(np.isfinite(intrinsic)):
        raise BadFrameError(key, f"calibrated_sensor {_shown(calib.get('token'))} ({camera}) has no finite 3x3 "
                                 f"camera_intrinsic ({_where(nusc, 'calibrated_sensor', calib)})")
    return intrinsic


def sample_cameras(nusc: NuScenes, sample: dict) -> list[CameraInfo]:
    key = sample["token"]
    cameras = []
    for name in CAMERA_NAMES:
        data = _sample_data(nusc, sample, name)
        calib = nusc.get("calibrated_sensor", data["calibrated_sensor_token"])
        intrinsic = _intrinsic(nusc, calib, name, key)
        extrinsic = np.eye(4)
        extrinsic[:3, :3] = _rotation(nusc, "calibrated_sensor", calib, key)
        extrinsic[:3, 3] = _numbers(nusc, "calibrated_sensor", calib, "translation", 3, key)
        if not np.all(np.isfinite(extrinsic)):
            raise BadFrameError(key, f"{_where(nusc, 'calibrated_sensor', calib)} ({name}): rotation / translation "
                                     "hold a non-finite number")
        cameras.append(
            CameraInfo(
                name=name,
                path=_string(nusc, "sample_data", data, "filename", key),
                width=_integer(nusc, "sample_data", data, "width", key, low=1),
                height=_integer(nusc, "sample_data", data, "height", key, low=1),
                intrinsic_33=tuple(tuple(row) for row in intrinsic.tolist()),
                sensor_to_ego_44=tuple(tuple(row) for row in extrinsic.tolist()),
            )
        )
    return cameras


@dataclass(frozen=True)
class _Annotation:
    """The fields of a sample_annotation record that occvla reads, checked."""

    instance_token: str
    category: str
    translation: tuple[float, float, float]
    rotation_33: np.ndarray  # NaN where the record's quaternion is not finite
    width_length_height: tuple[float, float, float]  # nuScenes stores w, l, h


def _annotation(nusc: NuScenes, token: str, key: str) -> _Annotation:
    ann = nusc.get("sample_annotation", token)  # the devkit indexed sample.anns from this table
    table = "sample_annotation"
    instance = _get(nusc, "instance", ann.get("instance_token"), f"{_where(nusc, table, ann)} field 'instance_token'", key)
    category = _get(nusc, "category", instance.get("category_token"),
                    f"{_where(nusc, 'instance', instance)} field 'category_token'", key)
    return _Annotation(
        instance_token=ann["instance_token"],
        category=_string(nusc, "category", category, "name", key),
        translation=_numbers(nusc, table, ann, "translation", 3, key),
        rotation_33=_rotation(nusc, table, ann, key),
        width_length_height=_numbers(nusc, table, ann, "size", 3, key),
    )


def _box_velocity(nusc: NuScenes, token: str, key: str) -> np.ndarray:
    """The devkit's centred-difference estimate (it reads the prev / next annotations and samples)."""
    table = "sample_annotation"
    ann = nusc.get(table, token)
    for link in ("prev", "next"):
        neighbour = ann.get(link)
        if isinstance(neighbour, str) and neighbour:  # "": none
            other = _get(nusc, table, neighbour, f"{_where(nusc, table, ann)} field {link!r}", key)
            _numbers(nusc, table, other, "translation", 3, key)  # named here, not as the devkit's KeyError
    try:
        velocity = np.asarray(nusc.box_velocity(token), dtype=np.float64)[:2]
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise BadFrameError(key, f"{_where(nusc, 'sample_annotation', ann)}: its velocity cannot be estimated from "
                                 f"its prev / next annotations ({type(exc).__name__}: {_shown(exc)})") from None
    return velocity


def sample_boxes(nusc: NuScenes, sample: dict, ego: EgoPose) -> list[ObjectBox]:
    key = sample["token"]
    ego_rotation = quaternion_to_matrix(ego.rotation_wxyz)
    ego_translation = np.asarray(ego.translation, dtype=np.float64)
    ego_yaw = yaw_of_matrix(ego_rotation)
    boxes = []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        box = _annotation(nusc, token, key)
        center = global_to_ego(np.asarray(box.translation)[None], ego_rotation, ego_translation)[0]
        yaw = wrap_angle(yaw_of_matrix(box.rotation_33) - ego_yaw)
        velocity = _box_velocity(nusc, token, key)
        velocity_ego = velocity @ ego_rotation[:2, :2] if np.all(np.isfinite(velocity)) else velocity
        width, length, height = box.width_length_height
        attribute_tokens = ann.get("attribute_tokens")
        if not isinstance(attribute_tokens, list):
            raise BadFrameError(key, f"{_where(nusc, 'sample_annotation', ann)} field 'attribute_tokens' must be a "
                                     f"list of attribute tokens, got {_shown(attribute_tokens)}")
        holder = f"{_where(nusc, 'sample_annotation', ann)} field 'attribute_tokens'"
        attributes = tuple(_string(nusc, "attribute", _get(nusc, "attribute", a, holder, key), "name", key)
                           for a in attribute_tokens)
        visibility = ann.get("visibility_token", "")
        boxes.append(
            ObjectBox(
                instance_token=box.instance_token,
                category=box.category,
                detection_name=category_to_detection_name(box.category),
                attributes=attributes,
                center_xyz=tuple(float(v) for v in center),
                size_lwh=(length, width, height),
                yaw=float(yaw),
                velocity_xy=tuple(float(v) for v in velocity_ego),
                num_lidar_pts=_integer(nusc, "sample_annotation", ann, "num_lidar_pts", key)
                if "num_lidar_pts" in ann else 0,
                visibility=int(visibility) if isinstance(visibility, str) and visibility.isdecimal() else 0,
            )
        )
    return boxes


def box_is_finite(box: ObjectBox) -> bool:
    return all(math.isfinite(v) for v in (*box.center_xyz, *box.size_lwh, box.yaw))


@dataclass(frozen=True)
class GlobalAgent:
    """An annotated agent of the detection classes, in the global frame (no velocity: cheap)."""

    instance_token: str
    detection_name: str
    translation: tuple[float, float, float]
    yaw: float
    length_width: tuple[float, float]


def sample_agents_global(nusc: NuScenes, sample: dict) -> list[GlobalAgent]:
    """The key frame's agents of the detection classes; those with a non-finite box are left out, as
    `box_is_finite` leaves them out of the frame's objects."""
    agents = []
    for token in sample["anns"]:
        box = _annotation(nusc, token, sample["token"])
        name = category_to_detection_name(box.category)
        if name is None:
            continue
        width, length, _ = box.width_length_height
        agent = GlobalAgent(box.instance_token, name, box.translation, yaw_of_matrix(box.rotation_33), (length, width))
        if all(math.isfinite(v) for v in (*agent.translation, agent.yaw, *agent.length_width)):
            agents.append(agent)
    return agents
