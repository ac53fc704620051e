"""The prepared split on disk: typed per-frame records, the index and their JSON I/O.

Layout of a split directory (written by `prepare`, read by `DrivingDataset`; no devkit needed):
    index.json              SplitIndex: format version, split, source roots, one entry per frame
    frames/<token>.json     FrameRecord of one key frame
    summary.json            counts, label distributions, skipped frames with reasons (written last)
    tokenizer/              the tiny tokenizer (transformers format)
Camera paths are relative to the nuScenes dataroot and occupancy paths to the Occ3D root, both
recorded (absolute) in the index so the split can point at data that stays where it is.
Floats are written with Python's shortest repr, so every number reads back bit-identical.

Every key frame of a scene is a record (the Occ3D / NuScenes-QA protocol scores them all). Which
frames each use takes is read from the record: a full `future_valid` (all 6 waypoints) for planning
L2 / collision, a `meta_action` (not None: at least `PrepareConfig.min_future_steps` future key
frames) for the CoT target, meta-action accuracy and the planner's training; `history_valid` flags
the padded history steps of a scene's first key frames.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path

from occvla.constants import CAMERA_NAMES, FUTURE_STEPS, HISTORY_STEPS
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.core.nuscenes_qa_vocabulary import QAPair
from occvla.data.errors import DataFormatError
from occvla.data.file_kind import not_a_regular_file
from occvla.data.frame_types import CameraInfo, ObjectBox
from occvla.data.safe_names import check_name, check_relative_path

SPLIT_FORMAT_VERSION = 3  # 2: compact future_agents; 3: every key frame, history_valid, optional labels
INDEX_FILENAME = "index.json"
SUMMARY_FILENAME = "summary.json"
FRAMES_DIRNAME = "frames"


@dataclass(frozen=True)
class AgentBox:
    """Another agent's box at a future key frame, in the *current* ego frame (for collision checks)."""

    instance_token: str
    detection_name: str
    center_xy: tuple[float, float]
    yaw: float
    length_width: tuple[float, float]


@dataclass(frozen=True)
class TextPair:
    prompt: str
    target: str


@dataclass(frozen=True)
class OmniDriveTexts:
    """A frame's OmniDrive-nuScenes texts (occvla/data/omnidrive.py): the scene description (0 or 1
    pair), the VQA pairs and the conversation turns, each a (prompt, target) pair."""

    description: tuple[TextPair, ...] = ()
    vqa: tuple[TextPair, ...] = ()
    conv: tuple[TextPair, ...] = ()


@dataclass(frozen=True)
class FrameRecord:
    sample_token: str
    scene_name: str
    frame_index: int  # position of the key frame in its scene
    timestamp_us: int
    cameras: tuple[CameraInfo, ...]  # order constants.CAMERA_NAMES
    occ_path: str  # relative to the Occ3D root
    ego_history: tuple[tuple[float, float], ...]  # (HISTORY_STEPS, 2), oldest first; (0, 0) where invalid
    history_valid: tuple[bool, ...]  # (HISTORY_STEPS,): False before the scene's first key frame
    ego_future: tuple[tuple[float, float], ...]  # (FUTURE_STEPS, 2); (0, 0) where invalid
    future_valid: tuple[bool, ...]
    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    # Labelled from the future; None when the frame has fewer than min_future_steps future key frames.
    meta_action: MetaAction | None
    past_meta_action: MetaAction | None  # labelled from the history only; None: too little history
    cot: TextPair  # target "" where meta_action is None (nothing to reason towards)
    description: TextPair
    qa: tuple[QAPair, ...]
    objects: tuple[ObjectBox, ...]  # annotated agents now, ego frame
    future_agents: tuple[tuple[AgentBox, ...], ...]  # per future step; empty where invalid
    # LIDAR_TOP's calibrated_sensor translation: the lidar's position in the ego frame (m). The field's
    # collision raster is centred on it. None in splits prepared before it was recorded.
    lidar_top_xyz: tuple[float, float, float] | None = None
    # Empty where the split was prepared without --omnidrive (or before OmniDrive was read).
    omnidrive: OmniDriveTexts = OmniDriveTexts()

    @property
    def has_full_future(self) -> bool:
        """All future waypoints exist: the frame is scored for planning L2 and collision."""
        return all(self.future_valid)

    @property
    def has_padded_history(self) -> bool:
        return not all(self.history_valid)


@dataclass(frozen=True)
class IndexEntry:
    sample_token: str
    scene_name: str
    num_qa: int
    has_meta_action: bool  # the record's meta_action is labelled (the frame has a CoT item to train on)
    # OmniDrive-nuScenes pairs of the record (0 in splits prepared without --omnidrive).
    num_omni_desc: int = 0
    num_omni_vqa: int = 0
    num_omni_conv: int = 0


@dataclass(frozen=True)
class SplitIndex:
    format_version: int
    split: str
    nuscenes_version: str
    nuscenes_dataroot: str
    occ3d_root: str
    entries: tuple[IndexEntry, ...]


# --- writing ---------------------------------------------------------------------------------

def _action_json(action: MetaAction | None) -> dict | None:
    if action is None:
        return None
    return {"velocity": action.velocity.name, "direction": action.direction.name}


def _plain(value):
    """Dataclasses -> dicts, tuples -> lists; like dataclasses.asdict without its deep copies
    (which made writing the records the slowest step of prepare)."""
    if isinstance(value, MetaAction):
        return _action_json(value)
    if is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _future_agents_json(steps: tuple[tuple[AgentBox, ...], ...]) -> dict:
    """Compact form: one row per agent ([instance_token, detection_name, length, width]) and per
    step [[agent row, x, y, yaw], ...], since an agent's identity and size repeat at every step
    (the plain form made this field two thirds of a record)."""
    rows: dict[str, int] = {}
    agents = []
    for step in steps:
        for box in step:
            if box.instance_token not in rows:
                rows[box.instance_token] = len(agents)
                agents.append([box.instance_token, box.detection_name, *box.length_width])
    return {
        "agents": agents,
        "steps": [[[rows[b.instance_token], *b.center_xy, b.yaw] for b in step] for step in steps],
    }


def _future_agents_from_json(content: dict) -> tuple[tuple[AgentBox, ...], ...]:
    agents = content["agents"]
    return tuple(
        tuple(
            AgentBox(agents[row][0], agents[row][1], (x, y), yaw, (agents[row][2], agents[row][3]))
            for row, x, y, yaw in step
        )
        for step in content["steps"]
    )


def record_to_json(record: FrameRecord) -> dict:
    content = _plain(record)
    content["future_agents"] = _future_agents_json(record.future_agents)
    return content


def write_json(path: Path, content) -> None:
    # allow_nan=False: a NaN must never reach disk silently; box velocities that the devkit cannot
    # estimate are written as null instead (see _finite_or_none).
    path.write_text(json.dumps(content, allow_nan=False, indent=None, separators=(",", ":")))


def frame_path(split_dir: Path, sample_token: str) -> Path:
    check_name(sample_token, f"{split_dir}: frame token")  # the token is the file name
    return Path(split_dir) / FRAMES_DIRNAME / f"{sample_token}.json"


def _finite_or_none(values):
    return [v if math.isfinite(v) else None for v in values]


def write_record(split_dir: Path, record: FrameRecord) -> None:
    content = record_to_json(record)
    for obj in content["objects"]:
        obj["velocity_xy"] = _finite_or_none(obj["velocity_xy"])
    write_json(frame_path(split_dir, record.sample_token), content)


def write_index(split_dir: Path, index: SplitIndex) -> None:
    write_json(Path(split_dir) / INDEX_FILENAME, _plain(index))


# --- reading ---------------------------------------------------------------------------------

def _numbers(values, n: int, where: str) -> tuple[float, ...]:
    """`n` finite numbers: a NaN or an infinity in a prepared record is refused, never trained on."""
    if not (isinstance(values, list) and len(values) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
        raise DataFormatError(f"{where}: expected a list of {n} numbers, got {values!r}")
    if not all(math.isfinite(v) for v in values):
        raise DataFormatError(f"{where}: holds a non-finite number {values!r}")
    return tuple(float(v) for v in values)


def _pairs(values, n: int, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(values, list) or len(values) != n:
        raise DataFormatError(f"{where}: expected a list of {n} [x, y] pairs")
    return tuple(_numbers(v, 2, f"{where}[{i}]") for i, v in enumerate(values))


def _flags(values, where: str) -> tuple[bool, ...]:
    if not (isinstance(values, list) and all(isinstance(v, bool) for v in values)):
        raise DataFormatError(f"{where}: expected a list of true / false, got {values!r}")
    return tuple(values)


def _action(content: dict | None, where: str) -> MetaAction | None:
    if content is None:
        return None
    try:
        return MetaAction(VelocityAction[content["velocity"]], DirectionAction[content["direction"]])
    except (KeyError, TypeError) as exc:
        raise DataFormatError(f"{where}: not a meta action ({content!r})") from exc


def _lidar_top_xyz(value, where: str) -> tuple[float, float, float] | None:
    if value is None:  # older splits: only the raster collision conventions need it, and say so
        return None
    return _numbers(value, 3, f"{where} field 'lidar_top_xyz'")


def _omnidrive(content: dict | None) -> OmniDriveTexts:
    """A malformed value raises KeyError / TypeError, named by record_from_json."""
    if content is None:  # splits prepared before OmniDrive was read
        return OmniDriveTexts()
    return OmniDriveTexts(**{name: tuple(TextPair(**p) for p in content[name]) for name in ("description", "vqa", "conv")})


def record_from_json(content: dict, where: str) -> FrameRecord:
    try:
        cameras = tuple(
            CameraInfo(
                c["name"], c["path"], int(c["width"]), int(c["height"]),
                tuple(tuple(r) for r in c["intrinsic_33"]), tuple(tuple(r) for r in c["sensor_to_ego_44"]),
            )
            for c in content["cameras"]
        )
        if tuple(c.name for c in cameras) != CAMERA_NAMES:
            raise DataFormatError(f"{where}: cameras must be {CAMERA_NAMES} in order")
        objects = tuple(
            ObjectBox(
                o["instance_token"], o["category"], o["detection_name"], tuple(o["attributes"]),
                _numbers(o["center_xyz"], 3, f"{where} field 'objects'[{i}] 'center_xyz'"),
                _numbers(o["size_lwh"], 3, f"{where} field 'objects'[{i}] 'size_lwh'"),
                _numbers([o["yaw"]], 1, f"{where} field 'objects'[{i}] 'yaw'")[0],
                tuple(float("nan") if v is None else v for v in o["velocity_xy"]), o["num_lidar_pts"],
                o["visibility"],
            )
            for i, o in enumerate(content["objects"])
        )
        future_agents = _future_agents_from_json(content["future_agents"])
        record = FrameRecord(
            sample_token=content["sample_token"],
            scene_name=content["scene_name"],
            frame_index=int(content["frame_index"]),
            timestamp_us=int(content["timestamp_us"]),
            cameras=cameras,
            occ_path=content["occ_path"],
            ego_history=_pairs(content["ego_history"], HISTORY_STEPS, f"{where} field 'ego_history'"),
            history_valid=_flags(content["history_valid"], f"{where} field 'history_valid'"),
            ego_future=_pairs(content["ego_future"], FUTURE_STEPS, f"{where} field 'ego_future'"),
            future_valid=_flags(content["future_valid"], f"{where} field 'future_valid'"),
            velocity=_numbers(content["velocity"], 2, f"{where} field 'velocity'"),
            acceleration=_numbers(content["acceleration"], 2, f"{where} field 'acceleration'"),
            meta_action=_action(content["meta_action"], f"{where} field 'meta_action'"),
            past_meta_action=_action(content["past_meta_action"], f"{where} field 'past_meta_action'"),
            cot=TextPair(**content["cot"]),
            description=TextPair(**content["description"]),
            qa=tuple(QAPair(**q) for q in content["qa"]),
            objects=objects,
            future_agents=future_agents,
            lidar_top_xyz=_lidar_top_xyz(content.get("lidar_top_xyz"), where),
            omnidrive=_omnidrive(content.get("omnidrive")),
        )
    except KeyError as exc:
        raise DataFormatError(f"{where}: frame record lacks field {exc}") from exc
    except (TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, DataFormatError):
            raise
        raise DataFormatError(f"{where}: malformed frame record ({exc})") from exc
    if len(record.future_valid) != FUTURE_STEPS or len(record.future_agents) != FUTURE_STEPS:
        raise DataFormatError(f"{where}: future_valid and future_agents need {FUTURE_STEPS} steps")
    if len(record.history_valid) != HISTORY_STEPS:
        raise DataFormatError(f"{where}: history_valid needs {HISTORY_STEPS} steps")
    # Names that eval, viz and the datasets join into paths (pictures, Occ3D labels, camera images).
    check_name(record.sample_token, f"{where} field 'sample_token'")
    check_name(record.scene_name, f"{where} field 'scene_name'")
    check_relative_path(record.occ_path, f"{where} field 'occ_path'")
    for camera in record.cameras:
        check_relative_path(camera.path, f"{where} field 'cameras' ({camera.name}) 'path'")
    return record


def _read_json(path: Path):
    problem = not_a_regular_file(path)  # before reading: a FIFO would block
    if problem is not None:
        raise DataFormatError(f"{path}: file {problem}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: not valid JSON ({exc})") from exc


def read_record(split_dir: Path, sample_token: str) -> FrameRecord:
    path = frame_path(split_dir, sample_token)
    return record_from_json(_read_json(path), str(path))


def read_index(split_dir: Path) -> SplitIndex:
    split_dir = Path(split_dir)
    path = split_dir / INDEX_FILENAME
    if not (split_dir / SUMMARY_FILENAME).is_file():
        # summary.json is written last: without it the split is incomplete (or not a split).
        raise DataFormatError(f"{split_dir}: not a complete prepared split (no {SUMMARY_FILENAME})")
    content = _read_json(path)
    try:
        index = SplitIndex(
            format_version=content["format_version"],
            split=content["split"],
            nuscenes_version=content["nuscenes_version"],
            nuscenes_dataroot=content["nuscenes_dataroot"],
            occ3d_root=content["occ3d_root"],
            entries=tuple(IndexEntry(**e) for e in content["entries"]),
        )
    except (KeyError, TypeError) as exc:
        raise DataFormatError(f"{path}: malformed split index ({exc})") from exc
    if index.format_version != SPLIT_FORMAT_VERSION:
        raise DataFormatError(
            f"{path}: split format version {index.format_version}, this code reads {SPLIT_FORMAT_VERSION}"
        )
    for i, entry in enumerate(index.entries):
        check_name(entry.sample_token, f"{path}: entries[{i}] field 'sample_token'")
        check_name(entry.scene_name, f"{path}: entries[{i}] field 'scene_name'")
    return index
