"""One scene of `prepare`: its key frames checked and turned into records (see prepare.py).

Shape legend: T time steps, N agents.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occvla.constants import FUTURE_STEPS
from occvla.core.geometry import global_to_ego, quaternion_to_matrix, wrap_angle, yaw_of_matrix
from occvla.core.meta_action import MetaAction
from occvla.core.nuscenes_qa_vocabulary import QAPair
from occvla.data import nuscenes_source as nus
from occvla.data.can_bus import GAP, CanBusReader, ScenePoseMessages
from occvla.data.control_causes import read_control_causes
from occvla.data.cot import (
    DESCRIPTION_PROMPT,
    build_cot,
    cot_prompt,
    format_cot,
    format_scene,
    scene_mentions,
)
from occvla.data.cot_source import SOURCE_TEMPLATE, AnnotatedChains
from occvla.data.errors import BadFrameError, DataFormatError
from occvla.data.file_kind import not_a_regular_file
from occvla.data.images import verify_image
from occvla.data.labeller import label_future_meta_action, past_meta_action_or_unknown
from occvla.data.lane_map import MAP_EXPANSION_DIR, LaneGraph, map_meta_action
from occvla.data.nuscenes_qa import QAFile, qa_path, read_qa_file
from occvla.data.occ3d import label_path, load_occ3d_label
from occvla.data.omnidrive import OmniDriveFiles, read_omnidrive
from occvla.data.prepare_config import PrepareConfig, PrepareSources
from occvla.data.records import AgentBox, FrameRecord, OmniDriveTexts, TextPair, write_record
from occvla.data.safe_names import check_name, check_relative_path
from occvla.data.trajectory import EgoWindow, ego_window, window_frames


def _check_image(dataroot: Path, camera: nus.CameraInfo, sample_token: str, decode: bool) -> None:
    path = dataroot / camera.path
    problem = not_a_regular_file(path)
    if problem is not None:
        raise BadFrameError(sample_token, f"camera image {path} ({camera.name}) {problem}")
    if not decode:
        if path.stat().st_size == 0:
            raise BadFrameError(sample_token, f"camera image {path} ({camera.name}) is empty")
        return
    try:
        # The size is compared from the header before the full decode (which truncated JPEGs need to fail).
        verify_image(path, f"camera image {path} ({camera.name})", (camera.width, camera.height), "sample_data")
    except DataFormatError as exc:
        raise BadFrameError(sample_token, str(exc)) from exc


def _agents_in_ego(agents: list[nus.GlobalAgent], ego: nus.EgoPose, radius_m: float) -> tuple[AgentBox, ...]:
    if not agents:
        return ()
    rotation = quaternion_to_matrix(ego.rotation_wxyz)
    ego_yaw = yaw_of_matrix(rotation)
    centers_N3 = global_to_ego(np.asarray([a.translation for a in agents]), rotation, np.asarray(ego.translation))
    return tuple(
        AgentBox(agent.instance_token, agent.detection_name, (float(x), float(y)),
                 wrap_angle(agent.yaw - ego_yaw), agent.length_width)
        for agent, (x, y, _) in zip(agents, centers_N3, strict=True)
        if math.hypot(x, y) <= radius_m
    )


@dataclass(frozen=True)
class Written:
    """What the index, the summary and the tokenizer need of a written record (the records
    themselves are not kept: a real split's objects and future boxes would fill memory)."""

    sample_token: str
    scene_name: str
    meta_action: MetaAction | None
    past_meta_action: MetaAction | None
    qa_kinds: tuple[str, ...]  # "<template_type>/h<num_hop>" per question
    full_future: bool
    padded_history: bool
    omni_counts: tuple[int, int, int] = (0, 0, 0)  # OmniDrive description / VQA / conversation pairs

    @classmethod
    def of(cls, record: FrameRecord) -> Written:
        omni = record.omnidrive
        return cls(record.sample_token, record.scene_name, record.meta_action, record.past_meta_action,
                   tuple(f"{q.template_type}/h{q.num_hop}" for q in record.qa), record.has_full_future,
                   record.has_padded_history, (len(omni.description), len(omni.vqa), len(omni.conv)))


def record_texts(record: FrameRecord) -> list[str]:
    """Every text of a record the tokenizer must cover."""
    texts = [record.cot.prompt, record.description.prompt, record.description.target]
    if record.cot.target:
        texts.append(record.cot.target)
    omni = record.omnidrive
    texts += [t for p in (*omni.description, *omni.vqa, *omni.conv) for t in (p.prompt, p.target)]
    return texts + [t for q in record.qa for t in (q.question, q.answer)]


@dataclass
class SceneResult:
    written: list[Written] = field(default_factory=list)
    texts: set[str] = field(default_factory=set)
    skipped: list[dict] = field(default_factory=list)
    qa_used: set[str] = field(default_factory=set)  # sample tokens whose questions went into records
    counts: Counter = field(default_factory=Counter)


def fail_or_skip(error: BadFrameError, config: PrepareConfig, skipped: list[dict]) -> None:
    if not config.skip_bad:
        raise error
    skipped.append({"key": error.key, "reason": error.reason})


class ScenePreparer:
    """Everything one scene needs, read once: the devkit tables, the lane map, the split's QA."""

    def __init__(self, sources: PrepareSources, split: str, config: PrepareConfig):
        self.sources, self.split, self.config = sources, split, config
        self.nusc = nus.open_nuscenes(sources.nuscenes_dataroot, sources.nuscenes_version)
        self.scenes = nus.scene_by_name(self.nusc)
        self.lanes = _load_lanes(sources.lanes_path)
        self.lane_graphs = self._load_hd_maps()  # by location; built before any fork, so workers share them
        self.qa_file = self._read_qa()
        self.qa = self.qa_file.by_sample
        self.omnidrive = self._read_omnidrive()
        self.control_causes = ({} if sources.control_truth_path is None
                               else read_control_causes(sources.control_truth_path, config.cot))
        self.annotated = None if sources.cot_from is None else AnnotatedChains.load(sources.cot_from)
        self.can_bus = CanBusReader(Path(sources.nuscenes_dataroot))

    def _load_hd_maps(self) -> dict[str, LaneGraph]:
        """The map expansion of every log location that has one (`maps/expansion/<location>.json`)."""
        if not self.config.use_hd_map:
            return {}
        root = Path(self.sources.nuscenes_dataroot)
        locations = sorted({log.get("location") for log in self.nusc.log if isinstance(log.get("location"), str)})
        return {loc: LaneGraph.load(root, loc, self.config.lane_match) for loc in locations
                if (root / MAP_EXPANSION_DIR / f"{loc}.json").is_file()}

    def _scene_graph(self, scene: dict) -> LaneGraph | None:
        if not self.lane_graphs:
            return None
        return self.lane_graphs.get(self.nusc.get("log", scene["log_token"]).get("location"))

    def _read_qa(self) -> QAFile:
        if self.sources.qa_root is None:
            return QAFile()
        # The official files cover all of v1.0-trainval: questions of samples outside the loaded
        # version (e.g. v1.0-mini) are skipped and counted in the summary, not an error.
        known = {sample["token"] for sample in self.nusc.sample}
        return read_qa_file(qa_path(self.sources.qa_root, self.split), known, skip_bad=self.config.skip_bad)

    def _read_omnidrive(self) -> OmniDriveFiles:
        if self.sources.omnidrive_root is None:
            return OmniDriveFiles()
        known = {sample["token"] for sample in self.nusc.sample}
        return read_omnidrive(self.sources.omnidrive_root, self.split, known, skip_bad=self.config.skip_bad)

    def prepare_scene(self, name: str, out_tmp: Path) -> SceneResult:
        """Write the records of one scene into `out_tmp`; what was written and skipped comes back."""
        result = SceneResult()
        scene = self.scenes.get(name)
        if scene is None:
            fail_or_skip(BadFrameError(f"scene:{name}", "listed in the Occ3D split but not in the nuScenes scene table"),
                         self.config, result.skipped)
            return result
        try:
            samples = nus.scene_samples(self.nusc, scene)
        except BadFrameError as error:
            fail_or_skip(error, self.config, result.skipped)
            return result
        table = Path(self.sources.nuscenes_dataroot) / self.sources.nuscenes_version
        for sample in samples:  # a token becomes frames/<token>.json and an Occ3D path: refused, not skipped
            check_name(sample["token"], f"{table / 'sample.json'}: a sample of scene {name!r}, field 'token'")
        result.counts["scenes"] += 1
        result.counts["key_frames"] += len(samples)
        poses, pose_errors = _scene_poses(self.nusc, samples)
        can = self.can_bus.scene(name)  # a malformed file is refused here (DataFormatError naming it)
        order_errors = nus.scene_time_order(self.nusc, scene, samples)  # by the later key frame of an interval
        agents_cache: dict = {}
        # Every key frame, as Occ3D / NuScenes-QA score them: the scene ends pad their windows.
        for index in range(len(samples)):
            token = samples[index]["token"]
            try:
                window = window_frames(index, len(samples))
                for frame in window:
                    if frame in pose_errors:  # as a non-finite pose: every frame whose window holds it
                        raise BadFrameError(token, pose_errors[frame])
                    if frame in order_errors and frame - 1 in window:  # every frame whose window spans it
                        raise BadFrameError(token, order_errors[frame])
                frame_counts: Counter = Counter()  # counted only once the frame is written
                record = self.frame_record(scene, samples, poses, index, self.qa.get(token, []), agents_cache,
                                           frame_counts, can)
                write_record(out_tmp, record)
            except BadFrameError as error:
                # Keyed by this frame: the error may come from a frame its window reads (a future agent's box).
                fail_or_skip(BadFrameError(token, error.reason), self.config, result.skipped)
                continue
            except DataFormatError:
                raise
            except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
                # A field that no check names (one the devkit reads itself): the frame is still named.
                reason = f"{self.nusc.table_root}: a table record this frame reads is malformed ({type(exc).__name__}: {exc})"
                fail_or_skip(BadFrameError(token, reason), self.config, result.skipped)
                continue
            result.counts.update(frame_counts)
            result.qa_used.add(token)
            result.written.append(Written.of(record))
            result.texts.update(record_texts(record))
        return result

    def frame_record(self, scene: dict, samples, poses, index: int, qa: list[QAPair], agents_cache,
                     counts: Counter | None = None, can: ScenePoseMessages | str | None = None) -> FrameRecord:
        """The record of key frame `index` of a scene; BadFrameError names what is wrong. `can`: the
        scene's CAN bus pose messages (the ego state is read from them), or why it has none."""
        sample, token = samples[index], samples[index]["token"]
        tokens = [s["token"] for s in samples]
        window = ego_window(poses, index, tokens)
        velocity, acceleration = _ego_state(window, can, poses[index].timestamp_us, counts)
        cameras = nus.sample_cameras(self.nusc, sample)
        for camera in cameras:
            check_relative_path(camera.path, f"{self.sources.nuscenes_dataroot}: sample_data of sample {token} "
                                             f"({camera.name}), field 'filename'")
            _check_image(Path(self.sources.nuscenes_dataroot), camera, token, decode=self.config.verify_images)
        occ_file = label_path(self.sources.occ3d_root, scene["name"], token)
        try:
            load_occ3d_label(occ_file)
        except DataFormatError as exc:
            raise BadFrameError(token, str(exc)) from exc
        lanes = self.lanes.get(scene["name"])
        future_xy = window.future_T2[window.future_valid_T]
        action = None  # too little future to label: the frame serves QA, description and occupancy only
        if len(future_xy) >= self.config.min_future_steps:
            action = label_future_meta_action(future_xy, window.velocity_2, self.config.labeller,
                                              lanes=_lanes_in_ego(lanes, poses[index]))
            # the HD map's direction where a map covers the scene and the ego's lanes match
            frames = [index] + [index + 1 + k for k in np.nonzero(window.future_valid_T)[0]]
            action, source = map_meta_action(self._scene_graph(scene), _global_poses(poses, frames), action)
            if counts is not None:
                counts[f"meta_direction_source:{source}"] += 1
        past = past_meta_action_or_unknown(window.history_T2, window.history_valid_T, window.velocity_2,
                                           self.config.labeller)
        boxes = nus.sample_boxes(self.nusc, sample, poses[index])
        controls = self.control_causes.get(token, ())
        cot_target = format_cot(build_cot(boxes, past, action, self.config.cot, controls)) if action is not None else ""
        if action is not None:
            source, kept_template_because = SOURCE_TEMPLATE, None
            if self.annotated is not None:
                cot_target, source, kept_template_because = self.annotated.target(token, action, cot_target)
            if counts is not None:
                counts[f"cot_source:{source}"] += 1
                if kept_template_because is not None:
                    counts[f"cot_template_because:{kept_template_because}"] += 1
        future_agents = []
        for step in range(FUTURE_STEPS):
            frame = index + 1 + step
            if not window.future_valid_T[step]:
                future_agents.append(())
                continue
            if frame not in agents_cache:
                agents_cache[frame] = nus.sample_agents_global(self.nusc, samples[frame])
            future_agents.append(_agents_in_ego(agents_cache[frame], poses[index], self.config.future_agent_radius_m))
        return FrameRecord(
            sample_token=token,
            scene_name=scene["name"],
            frame_index=index,
            timestamp_us=nus.sample_timestamp(self.nusc, sample),
            cameras=tuple(cameras),
            occ_path=str(occ_file.relative_to(self.sources.occ3d_root)),
            ego_history=tuple(tuple(float(v) for v in p) for p in window.history_T2),
            history_valid=tuple(bool(v) for v in window.history_valid_T),
            ego_future=tuple(tuple(float(v) for v in p) for p in window.future_T2),
            future_valid=tuple(bool(v) for v in window.future_valid_T),
            velocity=tuple(float(v) for v in velocity),
            acceleration=tuple(float(v) for v in acceleration),
            meta_action=action,
            past_meta_action=past,
            cot=TextPair(cot_prompt(past), cot_target),
            description=TextPair(DESCRIPTION_PROMPT, format_scene(scene_mentions(boxes, self.config.cot))),
            qa=tuple(qa),
            objects=tuple(boxes),
            future_agents=tuple(future_agents),
            lidar_top_xyz=nus.sample_lidar_top_xyz(self.nusc, sample),
            omnidrive=self.omnidrive.by_sample.get(token, OmniDriveTexts()),
        )


def _ego_state(window: EgoWindow, can: ScenePoseMessages | str | None, timestamp_us: int,
               counts: Counter | None) -> tuple[np.ndarray, np.ndarray]:
    """The key frame's (velocity, acceleration): the CAN bus's where it has a message within its
    tolerance, else the poses' backward differences (the reason counted). The labels keep reading the
    poses' velocity either way (a label is the trajectory's geometry, not the ego state)."""
    state = None if not isinstance(can, ScenePoseMessages) else can.state_at(timestamp_us)
    if counts is not None:
        counts["ego_state_source:" + ("ego_pose" if state is None else "can_bus")] += 1
        if state is None and can is not None:
            counts["ego_state_fallback:" + (can if isinstance(can, str) else GAP)] += 1
    if state is None:
        return window.velocity_2, window.acceleration_2
    return state.velocity_2, state.acceleration_2


def _scene_poses(nusc, samples: list[dict]) -> tuple[list[nus.EgoPose | None], dict[int, str]]:
    """Each key frame's ego pose, None where it cannot be read (the reason by key-frame index)."""
    poses: list[nus.EgoPose | None] = []
    errors: dict[int, str] = {}
    for index, sample in enumerate(samples):
        try:
            poses.append(nus.sample_ego_pose(nusc, sample))
        except BadFrameError as error:
            poses.append(None)
            errors[index] = error.reason
    return poses, errors


def _global_poses(poses: list[nus.EgoPose], frames: list[int]) -> np.ndarray:
    """(x, y, yaw) of the key frames' ego poses, global frame."""
    return np.array([[*poses[f].translation[:2], yaw_of_matrix(quaternion_to_matrix(poses[f].rotation_wxyz))]
                     for f in frames], dtype=np.float64)


def _load_lanes(path: Path | None) -> dict[str, list[dict]]:
    if path is None:
        return {}
    try:
        content = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataFormatError(f"{path}: lane map is not readable JSON ({exc})") from exc
    if not isinstance(content, dict):
        raise DataFormatError(f"{path}: lane map must map scene names to lane lists")
    return content


def _lanes_in_ego(lanes: list[dict] | None, ego: nus.EgoPose) -> list[dict] | None:
    """Lane centrelines moved from the global frame into the current ego frame."""
    if lanes is None:
        return None
    rotation = quaternion_to_matrix(ego.rotation_wxyz)
    translation = np.asarray(ego.translation)
    moved = []
    for lane in lanes:
        xy = np.asarray(lane["centerline_xy"], dtype=np.float64)
        xyz = np.concatenate([xy, np.full((len(xy), 1), translation[2])], axis=1)
        moved.append({**lane, "centerline_xy": global_to_ego(xyz, rotation, translation)[:, :2]})
    return moved
