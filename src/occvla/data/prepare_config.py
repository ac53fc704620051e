"""What `prepare` reads (PrepareSources) and how (PrepareConfig)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from occvla.config_validation import check_bool_fields, int_in_range, positive_int, positive_number
from occvla.constants import FUTURE_STEPS
from occvla.data.cot import CoTConfig
from occvla.data.errors import DataFormatError
from occvla.data.labeller import LabellerConfig
from occvla.data.lane_map import LaneMatchConfig
from occvla.data.tokenizer import DEFAULT_TINY_VOCAB_SIZE

SPLITS = ("train", "val")


@dataclass(frozen=True)
class PrepareSources:
    nuscenes_dataroot: Path
    nuscenes_version: str
    occ3d_root: Path
    qa_root: Path | None = None  # None: no QA pairs
    lanes_path: Path | None = None  # synthetic lane "map" (synth_lanes.json), used by the labeller
    omnidrive_root: Path | None = None  # OmniDrive-nuScenes (desc/ vqa/ conv/); None: no OmniDrive texts
    # a version-2 synthetic world's per-frame truth (lights, stop signs, limits for the CoT); None: none
    control_truth_path: Path | None = None
    # `occvla annotate`'s chains (an annotations JSONL, its review decisions beside it) for the CoT
    # targets; None: the template everywhere (occvla/data/cot_source.py)
    cot_from: Path | None = None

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
        try:
            world_version = json.loads((root / "synth_meta.json").read_text())["args"].get("world_version", 1)
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise DataFormatError(f"{root / 'synth_meta.json'}: unreadable ({exc})") from exc
        truth = root / "synth_truth.jsonl"
        if world_version >= 2 and not truth.is_file():
            raise DataFormatError(f"{truth}: missing (a world of version {world_version} names its lights and signs there)")
        return cls(root / "nuscenes", versions[0], root / "occ3d", root / "nuscenes_qa",
                   lanes if lanes.is_file() else None, control_truth_path=truth if world_version >= 2 else None)


@dataclass(frozen=True)
class PrepareConfig:
    # Future key frames a frame needs for a meta-action label (its CoT target, meta-action accuracy,
    # and the planner's training; the planning loss still masks missing waypoints). Every key frame is
    # prepared whatever the value: frames with less future serve QA, description and occupancy only.
    # Planning L2 / collision score frames with all FUTURE_STEPS waypoints, independent of this value.
    min_future_steps: int = FUTURE_STEPS
    future_agent_radius_m: float = 60.0  # future agent boxes kept for collision checks (3 s at 20 m/s)
    # Decode every camera image once (catches truncated files; costs a full decode of every image).
    # False: only check that each file exists and is not empty.
    verify_images: bool = True
    tokenizer_vocab_size: int = DEFAULT_TINY_VOCAB_SIZE
    skip_bad: bool = False
    # Processes preparing scenes in parallel (fork); the output does not depend on it.
    workers: int = 1
    cot: CoTConfig = field(default_factory=CoTConfig)
    labeller: LabellerConfig = field(default_factory=LabellerConfig)
    # Direction labels from the HD map where `<dataroot>/maps/expansion/<location>.json` exists
    # (occvla/data/lane_map.py); False: the trajectory rule everywhere.
    use_hd_map: bool = True
    lane_match: LaneMatchConfig = field(default_factory=LaneMatchConfig)

    def __post_init__(self):
        owner = "PrepareConfig"
        check_bool_fields(self)
        int_in_range(owner, "min_future_steps", self.min_future_steps, 1, FUTURE_STEPS)
        positive_number(owner, "future_agent_radius_m", self.future_agent_radius_m)
        positive_int(owner, "tokenizer_vocab_size", self.tokenizer_vocab_size)
        positive_int(owner, "workers", self.workers)
