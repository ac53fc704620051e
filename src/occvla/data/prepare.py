"""`prepare`: a nuScenes dataroot + Occ3D gts + NuScenes-QA questions (real or synthetic) -> a
prepared split (layout in records.py).

Every key frame with the full 2 s history and at least `min_future_steps` future key frames becomes
a record; frames nearer the scene ends are trimmed (counted in the summary). Bad input raises a
DataFormatError naming the file/record/field, or with `skip_bad` is skipped and listed in the
summary with its reason. The split is written to a temporary directory beside the output and
renamed into place only when complete, so a failed or interrupted run leaves nothing that looks
like a split.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS
from occvla.data import nuscenes_source as nus
from occvla.data.cot import DESCRIPTION_PROMPT, CoTConfig, build_cot, cot_prompt, format_cot, format_scene
from occvla.data.errors import BadFrameError, DataFormatError
from occvla.data.geometry import global_to_ego, quaternion_to_matrix, wrap_angle, yaw_of_matrix
from occvla.data.labeller import LabellerConfig, label_future_meta_action, label_past_meta_action
from occvla.data.meta_action import MetaAction
from occvla.data.nuscenes_qa import QAPair, load_qa, qa_path
from occvla.data.occ3d import label_path, load_occ3d_label, load_scene_split
from occvla.data.records import (
    FRAMES_DIRNAME,
    SPLIT_FORMAT_VERSION,
    SUMMARY_FILENAME,
    AgentBox,
    FrameRecord,
    IndexEntry,
    SplitIndex,
    TextPair,
    write_index,
    write_json,
    write_record,
)
from occvla.data.tokenizer import (
    DEFAULT_TINY_VOCAB_SIZE,
    TOKENIZER_DIRNAME,
    build_tiny_tokenizer,
    load_tokenizer,
)
from occvla.data.trajectory import ego_window, frames_with_window

SPLITS = ("train", "val")


@dataclass(frozen=True)
class PrepareSources:
    nuscenes_dataroot: Path
    nuscenes_version: str
    occ3d_root: Path
    qa_root: Path | None = None  # None: no QA pairs
    lanes_path: Path | None = None  # synthetic lane "map" (synth_lanes.json), used by the labeller

    @classmethod
    def synthetic(cls, root: Path) -> PrepareSources:
        """The layout `occvla synth --out ROOT` writes."""
        root = Path(root)
        if not (root / "synth_meta.json").is_file():
            raise DataFormatError(f"{root}: not a complete synthetic world (no synth_meta.json)")
        versions = sorted(p.name for p in (root / "nuscenes").glob("v1.0-*") if p.is_dir())
        if len(versions) != 1:
            raise DataFormatError(f"{root / 'nuscenes'}: expected one v1.0-* table folder, found {versions}")
        lanes = root / "synth_lanes.json"
        return cls(root / "nuscenes", versions[0], root / "occ3d", root / "nuscenes_qa",
                   lanes if lanes.is_file() else None)


@dataclass(frozen=True)
class PrepareConfig:
    min_future_steps: int = FUTURE_STEPS  # frames with fewer future key frames are trimmed
    future_agent_radius_m: float = 60.0  # future agent boxes kept for collision checks (3 s at 20 m/s)
    # Decode every camera image once (catches truncated files; ~60 ms a frame at nuScenes' 1600 x 900).
    # False: only check that each file exists and is not empty.
    verify_images: bool = True
    tokenizer_vocab_size: int = DEFAULT_TINY_VOCAB_SIZE
    skip_bad: bool = False
    cot: CoTConfig = field(default_factory=CoTConfig)
    labeller: LabellerConfig = field(default_factory=LabellerConfig)

    def __post_init__(self):
        if not (isinstance(self.min_future_steps, int) and 1 <= self.min_future_steps <= FUTURE_STEPS):
            raise ValueError(f"PrepareConfig.min_future_steps must be an int in [1, {FUTURE_STEPS}], "
                             f"got {self.min_future_steps!r}")
        if not (math.isfinite(self.future_agent_radius_m) and self.future_agent_radius_m > 0):
            raise ValueError(f"PrepareConfig.future_agent_radius_m must be positive, got {self.future_agent_radius_m!r}")


def _check_image(dataroot: Path, camera: nus.CameraInfo, sample_token: str, decode: bool) -> None:
    path = dataroot / camera.path
    if not path.is_file():
        raise BadFrameError(sample_token, f"camera image {path} ({camera.name}) is missing")
    if not decode:
        if path.stat().st_size == 0:
            raise BadFrameError(sample_token, f"camera image {path} ({camera.name}) is empty")
        return
    try:
        with Image.open(path) as image:
            image.load()  # a full decode: truncated JPEGs only fail here
            size = image.size
    except OSError as exc:
        raise BadFrameError(sample_token, f"camera image {path} ({camera.name}) is unreadable: {exc}") from exc
    if size != (camera.width, camera.height):
        raise BadFrameError(
            sample_token, f"camera image {path} is {size[0]}x{size[1]}, sample_data says {camera.width}x{camera.height}"
        )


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
class _Written:
    """What the index, the summary and the tokenizer need of a written record (the records
    themselves are not kept: a real split's objects and future boxes would fill memory)."""

    sample_token: str
    scene_name: str
    meta_action: MetaAction
    past_meta_action: MetaAction
    qa_kinds: tuple[str, ...]  # "<template_type>/h<num_hop>" per question
    partial_future: bool

    @classmethod
    def of(cls, record: FrameRecord) -> _Written:
        return cls(record.sample_token, record.scene_name, record.meta_action, record.past_meta_action,
                   tuple(f"{q.template_type}/h{q.num_hop}" for q in record.qa), not all(record.future_valid))


def record_texts(record: FrameRecord) -> list[str]:
    """Every text of a record the tokenizer must cover."""
    texts = [record.cot.prompt, record.cot.target, record.description.prompt, record.description.target]
    return texts + [t for q in record.qa for t in (q.question, q.answer)]


class _Preparer:
    def __init__(self, sources: PrepareSources, split: str, config: PrepareConfig):
        self.sources, self.split, self.config = sources, split, config
        self.nusc = nus.open_nuscenes(sources.nuscenes_dataroot, sources.nuscenes_version)
        self.lanes = _load_lanes(sources.lanes_path)
        self.skipped: list[dict] = []
        self.counts: Counter = Counter()

    def fail_or_skip(self, error: BadFrameError) -> None:
        if not self.config.skip_bad:
            raise error
        self.skipped.append({"key": error.key, "reason": error.reason})

    def qa_by_sample(self) -> dict[str, list[QAPair]]:
        grouped: dict[str, list[QAPair]] = {}
        if self.sources.qa_root is None:
            return grouped
        path = qa_path(self.sources.qa_root, self.split)
        known = {sample["token"] for sample in self.nusc.sample}
        for i, pair in enumerate(load_qa(path)):
            if pair.sample_token not in known:
                self.fail_or_skip(BadFrameError(
                    f"qa:{path.name}:questions[{i}]", f"sample_token {pair.sample_token!r} is not a nuScenes sample"
                ))
                continue
            grouped.setdefault(pair.sample_token, []).append(pair)
        return grouped

    def frame_record(self, scene: dict, samples, poses, index: int, qa: list[QAPair], agents_cache) -> FrameRecord:
        sample, token = samples[index], samples[index]["token"]
        tokens = [s["token"] for s in samples]
        window = ego_window(poses, index, tokens)
        cameras = nus.sample_cameras(self.nusc, sample)
        for camera in cameras:
            _check_image(Path(self.sources.nuscenes_dataroot), camera, token, decode=self.config.verify_images)
        occ_file = label_path(self.sources.occ3d_root, scene["name"], token)
        try:
            load_occ3d_label(occ_file)
        except DataFormatError as exc:
            raise BadFrameError(token, str(exc)) from exc
        lanes = self.lanes.get(scene["name"])
        future_xy = window.future_T2[window.future_valid_T]
        action = label_future_meta_action(future_xy, window.velocity_2, self.config.labeller,
                                          lanes=_lanes_in_ego(lanes, poses[index]))
        past = label_past_meta_action(window.history_T2, window.velocity_2, self.config.labeller)
        boxes = [b for b in nus.sample_boxes(self.nusc, sample, poses[index]) if nus.box_is_finite(b)]
        cot = build_cot(boxes, past, action, self.config.cot)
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
            timestamp_us=int(sample["timestamp"]),
            cameras=tuple(cameras),
            occ_path=str(occ_file.relative_to(self.sources.occ3d_root)),
            ego_history=tuple(tuple(float(v) for v in p) for p in window.history_T2),
            ego_future=tuple(tuple(float(v) for v in p) for p in window.future_T2),
            future_valid=tuple(bool(v) for v in window.future_valid_T),
            velocity=tuple(float(v) for v in window.velocity_2),
            acceleration=tuple(float(v) for v in window.acceleration_2),
            meta_action=action,
            past_meta_action=past,
            cot=TextPair(cot_prompt(past), format_cot(cot)),
            description=TextPair(DESCRIPTION_PROMPT, format_scene(cot.scene)),
            qa=tuple(qa),
            objects=tuple(boxes),
            future_agents=tuple(future_agents),
        )

    def run(self, out_tmp: Path, progress: bool) -> tuple[list[_Written], set[str], dict]:
        scene_names = load_scene_split(self.sources.occ3d_root, self.split)
        scenes = nus.scene_by_name(self.nusc)
        qa = self.qa_by_sample()
        needed = HISTORY_STEPS + 1 + self.config.min_future_steps
        written: list[_Written] = []
        texts: set[str] = set()
        for name in tqdm(scene_names, desc=f"prepare {self.split}", disable=not progress, unit="scene"):
            scene = scenes.get(name)
            if scene is None:
                self.fail_or_skip(BadFrameError(f"scene:{name}", "listed in the Occ3D split but not in the nuScenes scene table"))
                continue
            samples = nus.scene_samples(self.nusc, scene)
            if len(samples) < needed:
                self.fail_or_skip(BadFrameError(
                    f"scene:{name}",
                    f"scene has {len(samples)} key frames, the {HISTORY_STEPS}-frame history + current + "
                    f"{self.config.min_future_steps}-frame future window needs {needed}",
                ))
                continue
            self.counts["scenes"] += 1
            poses = [nus.sample_ego_pose(self.nusc, s) for s in samples]
            frames = frames_with_window(len(samples), self.config.min_future_steps)
            self.counts["frames_trimmed_at_scene_ends"] += len(samples) - len(frames)
            agents_cache: dict = {}
            for index in frames:
                token = samples[index]["token"]
                try:
                    record = self.frame_record(scene, samples, poses, index, qa.get(token, []), agents_cache)
                except BadFrameError as error:
                    self.fail_or_skip(error)
                    continue
                qa.pop(token, None)
                write_record(out_tmp, record)
                written.append(_Written.of(record))
                texts.update(record_texts(record))
        # Questions of trimmed or skipped frames, and of samples outside this split's scenes.
        self.counts["qa_dropped_outside_prepared_frames"] = sum(len(v) for v in qa.values())
        return written, texts, self.summary(written)

    def summary(self, records: list[_Written]) -> dict:
        def dist(values) -> dict:
            return dict(sorted(Counter(values).items()))

        return {
            "split": self.split,
            "nuscenes_version": self.sources.nuscenes_version,
            "num_scenes": self.counts["scenes"],
            "num_frames": len(records),
            "num_qa": sum(len(r.qa_kinds) for r in records),
            "frames_trimmed_at_scene_ends": self.counts["frames_trimmed_at_scene_ends"],
            "qa_dropped_outside_prepared_frames": self.counts["qa_dropped_outside_prepared_frames"],
            "meta_velocity": dist(r.meta_action.velocity.name for r in records),
            "meta_direction": dist(r.meta_action.direction.name for r in records),
            "meta_action": dist(r.meta_action.to_text() for r in records),
            "past_meta_action": dist(r.past_meta_action.to_text() for r in records),
            "qa_template_types": dist(kind for r in records for kind in r.qa_kinds),
            "frames_with_partial_future": sum(r.partial_future for r in records),
            "num_skipped": len(self.skipped),
            "skipped": self.skipped,
        }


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


def prepare_split(
    sources: PrepareSources,
    split: str,
    out_dir: Path,
    config: PrepareConfig = PrepareConfig(),
    tokenizer_from: Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write the prepared split to `out_dir` (atomically) and return its summary."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists (pass overwrite=True / --overwrite to replace it)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / FRAMES_DIRNAME).mkdir(parents=True)
    try:
        preparer = _Preparer(sources, split, config)
        records, texts, summary = preparer.run(tmp, progress)
        if not records:
            raise DataFormatError(f"{sources.nuscenes_dataroot}: split {split!r} produced no frames ({summary['skipped'][:3]})")
        tokenizer = (load_tokenizer(tokenizer_from) if tokenizer_from is not None
                     else build_tiny_tokenizer(sorted(texts), config.tokenizer_vocab_size))
        tokenizer.save_pretrained(str(tmp / TOKENIZER_DIRNAME))
        index = SplitIndex(
            format_version=SPLIT_FORMAT_VERSION,
            split=split,
            nuscenes_version=sources.nuscenes_version,
            nuscenes_dataroot=str(Path(sources.nuscenes_dataroot).resolve()),
            occ3d_root=str(Path(sources.occ3d_root).resolve()),
            entries=tuple(IndexEntry(r.sample_token, r.scene_name, len(r.qa_kinds)) for r in records),
        )
        write_index(tmp, index)
        write_json(tmp / SUMMARY_FILENAME, summary)  # last: marks the split complete
        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary
