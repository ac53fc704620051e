"""Reading a nuScenes dataroot (real v1.0-trainval / v1.0-mini or the synthetic v1.0-synth) with the
devkit: scenes as key-frame sequences, ego poses, camera calibration and annotated boxes.

The ego pose of a key frame is the one of its LIDAR_TOP sample_data (the key frame's reference
sensor in nuScenes). Boxes are returned in that ego frame (x forward, y left, z up).

Every field read here is checked where it is read: a missing or ill-typed field, or a token that points
at no record, is a BadFrameError naming the table file, the record's token and the field (so
`--skip-bad` can skip the frame). A non-finite number in an annotation is such an error too (the box
would otherwise have to be dropped, unseen); an ego pose's pass through to the callers, which refuse
them for the frames whose window holds the pose. Tokens are unique in each table and scene names in
the scene table: the devkit and `scene_by_name` would otherwise keep one record and drop the other.

Time moves forward within a scene (`scene_time_order`): each key frame, and per channel each capture
(key frame or sweep) and its ego pose, is later than the one before it; an interval that goes back is
refused for the frames whose window spans it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from occvla.constants import CAMERA_NAMES
from occvla.core.geometry import global_to_ego, quaternion_to_matrix, wrap_angle, yaw_of_matrix
from occvla.data.devkit import NuScenes, category_to_detection_name
from occvla.data.errors import BadFrameError, DataFormatError
from occvla.data.frame_types import CameraInfo, ObjectBox
from occvla.data.trajectory import EgoPose

# The 13 tables the devkit's NuScenes class loads (nuscenes-devkit 1.2.0, NuScenes.table_names).
NUSCENES_TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
REFERENCE_SENSOR = "LIDAR_TOP"
_SHOWN_VALUE_CHARS = 80  # a bad value is quoted in the error up to this length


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
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (json.JSONDecodeError, UnicodeDecodeError, TypeError, AttributeError) as exc:
        raise DataFormatError(f"{_find_bad_table(table_root)} ({type(exc).__name__}: {exc})") from exc
    except KeyError as exc:
        raise DataFormatError(f"{table_root}: the devkit cannot index the tables: a record lacks field {exc}, "
                              f"or a record points at token {exc}, which no table holds") from exc
    except Exception as exc:  # the devkit's own checks raise a bare Exception (e.g. a map without log_tokens)
        raise DataFormatError(f"{table_root}: the nuScenes devkit cannot load the tables "
                              f"({type(exc).__name__}: {exc})") from exc
    _check_unique_tokens(nusc)
    return nusc


def _check_unique_tokens(nusc: NuScenes) -> None:
    """The devkit indexes each table by token, the last record winning: a second record with a token
    would shadow the first (an annotation read twice, the other never), so it is refused."""
    for name in NUSCENES_TABLES:
        first_at: dict = {}
        for position, record in enumerate(getattr(nusc, name)):
            token = record.get("token")
            if token in first_at:
                raise DataFormatError(f"{nusc.table_root}/{name}.json: records {first_at[token]} and {position} both "
                                      f"have token {_shown(token)}: tokens must be unique")
            first_at[token] = position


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
        if name in scenes:  # a choice between the two would drop one silently
            raise DataFormatError(f"{nusc.table_root}/scene.json records {_shown(scenes[name].get('token'))} and "
                                  f"{_shown(scene.get('token'))} both have name {_shown(name)}: scene names must be "
                                  "unique")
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
        if sample.get("scene_token") != scene["token"]:  # two scenes would write (and count) its frame
            raise BadFrameError(key, f"{holder} leads to sample {token!r}, whose field 'scene_token' is "
                                     f"{_shown(sample.get('scene_token'))}, not this scene's {scene['token']!r}")
        samples.append(sample)
        holder = f"{_where(nusc, 'sample', sample)} field 'next'"
        token = _string(nusc, "sample", sample, "next", key, allow_empty=True)
    return samples


def sample_timestamp(nusc: NuScenes, sample: dict) -> int:
    """The key frame's timestamp (µs), checked."""
    return _integer(nusc, "sample", sample, "timestamp", sample["token"])


# --- time order ---------------------------------------------------------------------------------
# Everything timed between two key frames must move forward: a repeated or backward timestamp is a
# corrupt table, and the devkit would divide by it unasked (box_velocity's centred difference doubles
# where two key frames share a timestamp, and is infinite where its two neighbours do).


def _later(nusc: NuScenes, table: str, record: dict, before: dict, key: str, what: str) -> str | None:
    """Why `record` is not later than `before` (both of `table`), or None when it is."""
    now, then = (_integer(nusc, table, r, "timestamp", key) for r in (record, before))
    if now > then:
        return None
    return (f"{_where(nusc, table, record)} field 'timestamp' ({now}) is not later than that of record "
            f"{_shown(before.get('token'))} ({then}), {what}: timestamps must increase")


def _captures_between(nusc: NuScenes, start: dict, end_token, key: str) -> list[dict]:
    """One channel's sample_data from key-frame capture `start` along `next` to the next key frame's
    capture (`end_token`), both included; just the two where the chain does not lead there."""
    chain, seen = [start], {start.get("token")}
    token = start.get("next")
    while isinstance(token, str) and token and token not in seen:
        if token == end_token:
            break
        data = _get(nusc, "sample_data", token, f"{_where(nusc, 'sample_data', chain[-1])} field 'next'", key)
        if data.get("is_key_frame") is True:
            break  # another key frame's capture first: the chain does not lead to `end_token`
        chain.append(data)
        seen.add(token)
        token = data.get("next")
    end = _get(nusc, "sample_data", end_token, "the sample's data", key)
    return [*chain, end]


def _interval_out_of_order(nusc: NuScenes, before: dict, after: dict, scene_name: str) -> str | None:
    """Why something timed from key frame `before` to key frame `after` goes back in time, or None:
    the samples, then per channel the captures (key frames and the sweeps between) and their ego poses."""
    key = after["token"]
    reason = _later(nusc, "sample", after, before, key, f"the key frame before it in scene {scene_name!r}")
    if reason is not None:
        return reason
    data_before, data_after = before.get("data"), after.get("data")
    if not (isinstance(data_before, dict) and isinstance(data_after, dict)):
        return None  # named where a frame reads its sensors
    for channel in sorted(set(data_before) & set(data_after), key=str):
        start = _get(nusc, "sample_data", data_before[channel], f"{_where(nusc, 'sample', before)} field 'data'", key)
        chain = _captures_between(nusc, start, data_after[channel], key)
        for earlier, later in pairwise(chain):
            reason = _later(nusc, "sample_data", later, earlier, key, f"the {channel} capture before it")
            if reason is not None:
                return reason
            poses = [_get(nusc, "ego_pose", d.get("ego_pose_token"),
                          f"{_where(nusc, 'sample_data', d)} field 'ego_pose_token'", key) for d in (earlier, later)]
            reason = _later(nusc, "ego_pose", poses[1], poses[0], key,
                            f"the ego pose of the {channel} capture before it")
            if reason is not None:
                return reason
    return None


def scene_time_order(nusc: NuScenes, scene: dict, samples: list[dict]) -> dict[int, str]:
    """Key-frame index i -> why the interval from key frame i - 1 to i goes back in time (a timestamp
    of a sample, a sample_data or an ego pose not later than the one before it); empty when none does.
    A record that cannot be read is the interval's reason too."""
    errors = {}
    for index in range(1, len(samples)):
        try:
            reason = _interval_out_of_order(nusc, samples[index - 1], samples[index], scene["name"])
        except BadFrameError as error:
            reason = error.reason
        if reason is not None:
            errors[index] = reason
    return errors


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


def _finite(nusc: NuScenes, table: str, record: dict, name: str, count: int, key: str) -> tuple[float, ...]:
    values = _numbers(nusc, table, record, name, count, key)
    if not all(math.isfinite(v) for v in values):
        raise BadFrameError(key, f"{_where(nusc, table, record)} field {name!r} holds a non-finite number "
                                 f"{_shown(list(values))}")
    return values


def _rotation(nusc: NuScenes, table: str, record: dict, key: str, finite: bool = False) -> np.ndarray:
    """The record's rotation quaternion as a matrix; all NaN where it holds a non-finite number, or
    with `finite` a BadFrameError naming it."""
    read = _finite if finite else _numbers
    wxyz = read(nusc, table, record, "rotation", 4, key)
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
        translation=_finite(nusc, table, ann, "translation", 3, key),
        rotation_33=_rotation(nusc, table, ann, key, finite=True),
        width_length_height=_finite(nusc, table, ann, "size", 3, key),
    )


def _annotation_time(nusc: NuScenes, ann: dict, key: str) -> int:
    holder = f"{_where(nusc, 'sample_annotation', ann)} field 'sample_token'"
    return _integer(nusc, "sample", _get(nusc, "sample", ann.get("sample_token"), holder, key), "timestamp", key)


def _check_neighbour_time(nusc: NuScenes, ann: dict, other: dict, link: str, key: str) -> None:
    """An instance's annotations run forward in time: `prev` in an earlier sample, `next` in a later one
    (the devkit's velocity is their difference over the time between: backward, it flips or divides by 0)."""
    own, theirs = _annotation_time(nusc, ann, key), _annotation_time(nusc, other, key)
    if (theirs < own) if link == "prev" else (theirs > own):
        return
    order = "earlier" if link == "prev" else "later"
    raise BadFrameError(key, f"{_where(nusc, 'sample_annotation', ann)} field {link!r} points at annotation "
                             f"{_shown(other.get('token'))} of a sample at {theirs}, not {order} than its own "
                             f"({own}): an instance's annotations must be in time order")


def _box_velocity(nusc: NuScenes, token: str, key: str) -> np.ndarray:
    """The devkit's centred-difference estimate (it reads the prev / next annotations and samples)."""
    table = "sample_annotation"
    ann = nusc.get(table, token)
    for link in ("prev", "next"):
        neighbour = ann.get(link)
        if isinstance(neighbour, str) and neighbour:  # "": none
            other = _get(nusc, table, neighbour, f"{_where(nusc, table, ann)} field {link!r}", key)
            _numbers(nusc, table, other, "translation", 3, key)  # named here, not as the devkit's KeyError
            _check_neighbour_time(nusc, ann, other, link, key)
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


@dataclass(frozen=True)
class GlobalAgent:
    """An annotated agent of the detection classes, in the global frame (no velocity: cheap)."""

    instance_token: str
    detection_name: str
    translation: tuple[float, float, float]
    yaw: float
    length_width: tuple[float, float]


def sample_agents_global(nusc: NuScenes, sample: dict) -> list[GlobalAgent]:
    """The key frame's agents of the detection classes (a non-finite box is a BadFrameError, as in
    `sample_boxes`)."""
    agents = []
    for token in sample["anns"]:
        box = _annotation(nusc, token, sample["token"])
        name = category_to_detection_name(box.category)
        if name is None:
            continue
        width, length, _ = box.width_length_height
        agents.append(GlobalAgent(box.instance_token, name, box.translation, yaw_of_matrix(box.rotation_33),
                                  (length, width)))
    return agents
