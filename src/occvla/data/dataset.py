"""A prepared split as a torch Dataset of typed samples, and the collate that makes a DrivingBatch
(an `Observation` of the model's inputs and the `Targets` it is trained and scored against). Images and
text go through `occvla.data.processor`, the one processor `occvla.eval.predict` uses too.

Shape legend: V camera views (6, order constants.CAMERA_NAMES), C=3, H=W=image_size, X/Y/Z the
model's occupancy grid, T horizon, L text length.

Items: one per frame for each of the "cot" and "description" tasks, one per (frame, question) for
"qa" and per (frame, pair) for the OmniDrive tasks ("omni_desc", "omni_vqa", "omni_conv"), in index
order (frame-major, then the configured task order). A "cot" item exists only for frames with a
meta-action label (the others have no CoT target) unless `cot_on_every_frame` (evaluation: every key
frame's prompt is run, occupancy being scored on all). `task_repeats` lists a task's items that many
times (the training mixture: a frame has one CoT but ~8 synthetic / ~13 NuScenes-QA questions, so
without repeats the chain of thought the planner reads is ~10 % of the text items).
Nothing in `__getitem__` is random (no augmentation), so an item is a pure function of (split, config,
index); `seed` and `set_epoch` exist so that a future augmentation must draw from them, never from
global RNG state.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from occvla.config_validation import (
    check_bool_fields,
    non_negative_int,
    positive_int,
    positive_number,
    require_enum,
)
from occvla.constants import NUM_VIEWS, OCC_GRID_SHAPE
from occvla.core.meta_action import FALLBACK_META_ACTION
from occvla.data.batch import DrivingBatch, Observation, Targets
from occvla.data.cot import action_spans
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_occ3d_label
from occvla.data.occ_pool import block_factors, pool_mask, pool_semantics
from occvla.data.processor import (
    DrivingProcessor,
    normalize_views,
    pad_label_weights,
    pad_prompts,
    pad_training_texts,
)
from occvla.data.records import FrameRecord, SplitIndex, read_index, read_record
from occvla.data.tokenizer import TokenizedText

RECORD_CACHE_SIZE = 256  # frames kept parsed per worker (QA items revisit their frame)
BYTES_PER_MIB = 1 << 20


@dataclass(frozen=True)
class DatasetConfig:
    image_size: int = 224
    image_tokens_per_view: int = 256  # PaliGemma2-224: (224 / 14)^2
    occ_grid_xyz: tuple[int, int, int] = OCC_GRID_SHAPE
    occ_mask: OccMaskMode = OccMaskMode.CAMERA
    tasks: tuple[TextTask, ...] = (TextTask.COT,)
    task_repeats: tuple[tuple[TextTask, int], ...] = ()  # (task, times each of its items is listed)
    max_text_length: int = 2048
    seed: int = 0
    # Decoded frames (resized uint8 views + pooled occupancy and mask) kept per worker, LRU, MiB:
    # JPEG decoding and label decompression + pooling are nearly all of an item's cost, and QA items
    # and later epochs revisit the same frames. 0 disables it.
    frame_cache_mib: int = 512
    # A "cot" item for frames without a meta-action label too (their target is empty): evaluation runs
    # every frame's prompt (occupancy is scored on every key frame); training must not (no target).
    cot_on_every_frame: bool = False
    # Weight of a CoT target's action words in the text loss (`cot.action_spans`: the History and
    # Meta action lines; the loss is then the weighted mean). 1.0: the plain
    # mean over target tokens. Training sets it; the validation and evaluation sets keep 1.0, so their
    # losses compare across recipes.
    cot_action_loss_weight: float = 1.0

    def __post_init__(self):
        owner = "DatasetConfig"
        check_bool_fields(self)
        for name in ("image_size", "max_text_length"):
            positive_int(owner, name, getattr(self, name))
        for name in ("image_tokens_per_view", "frame_cache_mib"):
            non_negative_int(owner, name, getattr(self, name))
        positive_number(owner, "cot_action_loss_weight", self.cot_action_loss_weight)
        if not (isinstance(self.occ_grid_xyz, tuple) and len(self.occ_grid_xyz) == 3):
            raise ValueError(f"{owner}.occ_grid_xyz must be a tuple (x, y, z), got {self.occ_grid_xyz!r}")
        block_factors(OCC_GRID_SHAPE, self.occ_grid_xyz)  # ValueError naming the axis that does not divide
        require_enum(owner, "occ_mask", self.occ_mask, OccMaskMode)
        if not isinstance(self.tasks, tuple) or not self.tasks:
            raise ValueError(f"{owner}.tasks must be a non-empty tuple of distinct TextTask members, got {self.tasks!r}")
        for i, task in enumerate(self.tasks):
            require_enum(owner, f"tasks[{i}]", task, TextTask)
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"{owner}.tasks must be a non-empty tuple of distinct TextTask members, got {self.tasks!r}")
        for entry in self.task_repeats:
            if not isinstance(entry, tuple) or len(entry) != 2 or entry[0] not in self.tasks:
                raise ValueError(f"{owner}.task_repeats entries must be (one of tasks "
                                 f"{[t.value for t in self.tasks]}, int >= 1), got {entry!r}")
            positive_int(owner, f"task_repeats[{entry[0].value}]", entry[1])
        if len({task for task, _ in self.task_repeats}) != len(self.task_repeats):
            raise ValueError(f"{owner}.task_repeats names a task twice: {self.task_repeats!r}")

    @classmethod
    def tiny(cls, **overrides) -> DatasetConfig:
        """What the tiny test/demo models use: 112 px, 16-px patches -> 49 tokens per view, (100, 100, 8)."""
        values = dict(image_size=112, image_tokens_per_view=49, occ_grid_xyz=(100, 100, 8), max_text_length=512)
        return cls(**{**values, **overrides})


@dataclass
class DrivingSample:
    """One item; `collate_driving` stacks and pads these into a DrivingBatch."""

    images_VCHW: torch.Tensor  # float32
    occ_labels_XYZ: torch.Tensor  # int64
    occ_mask_XYZ: torch.Tensor  # bool
    ego_history_T2: torch.Tensor
    history_valid_T: torch.Tensor
    ego_future_T2: torch.Tensor
    future_valid_T: torch.Tensor
    velocity_2: torch.Tensor
    acceleration_2: torch.Tensor
    meta_velocity: int
    meta_direction: int
    meta_action_valid: bool
    input_ids: list[int]
    token_type_ids: list[int]
    labels: list[int]
    prompt_ids: list[int]
    label_weights: list[float] | None  # None: every label weighs 1.0
    sample_token: str
    prompt_text: str
    target_text: str
    task: str


@dataclass(frozen=True)
class FrameArrays:
    images_VHWC: np.ndarray  # uint8, resized to the config's image size
    semantics_XYZ: np.ndarray  # uint8 class ids at the model grid
    mask_XYZ: np.ndarray  # bool

    @property
    def nbytes(self) -> int:
        return self.images_VHWC.nbytes + self.semantics_XYZ.nbytes + self.mask_XYZ.nbytes


class _ArrayCache:
    """LRU of FrameArrays bounded in bytes; cached arrays are made read-only so no caller can
    change what a later item will see."""

    def __init__(self, budget_bytes: int):
        self.budget_bytes = budget_bytes
        self.entries: OrderedDict[int, FrameArrays] = OrderedDict()
        self.nbytes = 0

    def get(self, key: int) -> FrameArrays | None:
        arrays = self.entries.get(key)
        if arrays is not None:
            self.entries.move_to_end(key)
        return arrays

    def put(self, key: int, arrays: FrameArrays) -> None:
        if arrays.nbytes > self.budget_bytes:
            return
        for array in (arrays.images_VHWC, arrays.semantics_XYZ, arrays.mask_XYZ):
            array.flags.writeable = False
        self.entries[key] = arrays
        self.nbytes += arrays.nbytes
        while self.nbytes > self.budget_bytes:
            _, old = self.entries.popitem(last=False)
            self.nbytes -= old.nbytes


# Tasks with several items per frame: the IndexEntry field that counts them.
_PAIR_COUNT = {TextTask.QA: "num_qa", TextTask.OMNI_DESC: "num_omni_desc", TextTask.OMNI_VQA: "num_omni_vqa",
               TextTask.OMNI_CONV: "num_omni_conv"}


@dataclass(frozen=True)
class _Item:
    frame: int  # index entry
    task: TextTask
    qa: int  # pair index within the frame's pairs of the task (QA and OmniDrive items; else 0)


class DrivingDataset(Dataset):
    def __init__(self, split_dir: Path, config: DatasetConfig, tokenizer,
                 nuscenes_dataroot: Path | None = None, occ3d_root: Path | None = None):
        """`nuscenes_dataroot` / `occ3d_root` override the source roots recorded in the index
        (for a split whose source data moved)."""
        self.split_dir = Path(split_dir)
        self.config = config
        self.index: SplitIndex = read_index(self.split_dir)
        self.nuscenes_dataroot = Path(nuscenes_dataroot or self.index.nuscenes_dataroot)
        self.occ3d_root = Path(occ3d_root or self.index.occ3d_root)
        self.processor = DrivingProcessor(tokenizer, config.image_size, config.image_tokens_per_view * NUM_VIEWS,
                                          config.max_text_length)
        self.pad_token_id = tokenizer.pad_token_id
        self.items: list[_Item] = []
        repeats = dict(config.task_repeats)
        for frame, entry in enumerate(self.index.entries):
            for task in config.tasks:
                if task in _PAIR_COUNT:
                    items = [_Item(frame, task, q) for q in range(getattr(entry, _PAIR_COUNT[task]))]
                elif task is TextTask.COT and not (entry.has_meta_action or config.cot_on_every_frame):
                    items = []
                else:
                    items = [_Item(frame, task, 0)]
                self.items += items * repeats.get(task, 1)
        self.epoch = 0
        self._records: OrderedDict[int, FrameRecord] = OrderedDict()
        self._frames = _ArrayCache(config.frame_cache_mib * BYTES_PER_MIB)

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    @property
    def collate_fn(self):
        return functools.partial(collate_driving, pad_token_id=self.pad_token_id)

    def record(self, frame: int) -> FrameRecord:
        if frame not in self._records:
            self._records[frame] = read_record(self.split_dir, self.index.entries[frame].sample_token)
            if len(self._records) > RECORD_CACHE_SIZE:
                self._records.popitem(last=False)
        return self._records[frame]

    def frame_arrays(self, frame: int) -> FrameArrays:
        """The decoded views and the model-grid occupancy of a frame, through the LRU cache."""
        arrays = self._frames.get(frame)
        if arrays is None:
            record = self.record(frame)
            where = f"{self.split_dir} frame {record.sample_token}"
            images = self.processor.load_views([self.nuscenes_dataroot / c.path for c in record.cameras], where,
                                               [(c.width, c.height) for c in record.cameras])
            try:
                semantics, mask = self._load_occupancy(record)
            except DataFormatError as exc:
                raise DataFormatError(f"{where}: {exc}") from exc
            arrays = FrameArrays(images, semantics, mask)
            self._frames.put(frame, arrays)
        return arrays

    def _load_occupancy(self, record: FrameRecord) -> tuple[np.ndarray, np.ndarray]:
        mode = self.config.occ_mask
        keys = {OccMaskMode.CAMERA: ("semantics", "mask_camera"), OccMaskMode.LIDAR: ("semantics", "mask_lidar"),
                OccMaskMode.NONE: ("semantics",)}[mode]
        label = load_occ3d_label(self.occ3d_root / record.occ_path, keys)
        grid = self.config.occ_grid_xyz
        semantics = pool_semantics(label.semantics_XYZ, grid)
        if mode is OccMaskMode.CAMERA:
            mask = pool_mask(label.mask_camera_XYZ, grid)
        elif mode is OccMaskMode.LIDAR:
            mask = pool_mask(label.mask_lidar_XYZ, grid)
        else:
            mask = np.ones(grid, dtype=bool)
        return semantics, mask

    def _text(self, record: FrameRecord, item: _Item) -> tuple[str, str]:
        if item.task is TextTask.COT:
            return record.cot.prompt, record.cot.target
        if item.task is TextTask.DESCRIPTION:
            return record.description.prompt, record.description.target
        if item.task is TextTask.QA:
            pair = record.qa[item.qa]
            return pair.question, pair.answer
        omni = record.omnidrive
        pairs = {TextTask.OMNI_DESC: omni.description, TextTask.OMNI_VQA: omni.vqa, TextTask.OMNI_CONV: omni.conv}
        pair = pairs[item.task][item.qa]
        return pair.prompt, pair.target

    def __getitem__(self, i: int) -> DrivingSample:
        item = self.items[i]
        record = self.record(item.frame)
        where = f"{self.split_dir} frame {record.sample_token}"
        arrays = self.frame_arrays(item.frame)
        # One copy to contiguous float VCHW; the cached (read-only) uint8 views are never touched.
        images_VCHW = normalize_views(arrays.images_VHWC)
        prompt, target = self._text(record, item)
        label = record.meta_action if record.meta_action is not None else FALLBACK_META_ACTION
        weighted = item.task is TextTask.COT and self.config.cot_action_loss_weight != 1.0
        spans = action_spans(target) if weighted else ()  # an unweighted item skips the offsets too
        text = self.processor.encode_training(prompt, target, where=f"{where} task {item.task.value}",
                                              weighted_spans=spans, span_weight=self.config.cot_action_loss_weight)
        return DrivingSample(
            images_VCHW=images_VCHW,
            occ_labels_XYZ=torch.from_numpy(arrays.semantics_XYZ.astype(np.int64)),
            occ_mask_XYZ=torch.from_numpy(arrays.mask_XYZ.copy()),
            ego_history_T2=torch.tensor(record.ego_history, dtype=torch.float32),
            history_valid_T=torch.tensor(record.history_valid, dtype=torch.bool),
            ego_future_T2=torch.tensor(record.ego_future, dtype=torch.float32),
            future_valid_T=torch.tensor(record.future_valid, dtype=torch.bool),
            velocity_2=torch.tensor(record.velocity, dtype=torch.float32),
            acceleration_2=torch.tensor(record.acceleration, dtype=torch.float32),
            # Unlabelled frames carry the fallback's ids, flagged invalid (like zero future waypoints).
            meta_velocity=int(label.velocity),
            meta_direction=int(label.direction),
            meta_action_valid=record.meta_action is not None,
            input_ids=text.input_ids,
            token_type_ids=text.token_type_ids,
            labels=text.labels,
            prompt_ids=text.prompt_ids,
            label_weights=text.label_weights,
            sample_token=record.sample_token,
            prompt_text=prompt,
            target_text=target,
            task=item.task.value,
        )


def collate_driving(samples: list[DrivingSample], pad_token_id: int) -> DrivingBatch:
    """Stack samples; text right-padded for training (Targets), prompts left-padded for generation
    (Observation)."""
    prompt_ids, prompt_mask = pad_prompts([s.prompt_ids for s in samples], pad_token_id)
    texts = [TokenizedText(s.input_ids, s.token_type_ids, s.labels, s.prompt_ids, s.label_weights) for s in samples]
    input_ids, attention, token_types, labels = pad_training_texts(texts, pad_token_id)
    observation = Observation(
        images_BVCHW=torch.stack([s.images_VCHW for s in samples]),
        prompt_ids_BP=prompt_ids,
        prompt_mask_BP=prompt_mask,
        ego_history_BT2=torch.stack([s.ego_history_T2 for s in samples]),
        history_valid_BT=torch.stack([s.history_valid_T for s in samples]),
        velocity_B2=torch.stack([s.velocity_2 for s in samples]),
        acceleration_B2=torch.stack([s.acceleration_2 for s in samples]),
    )
    targets = Targets(
        occ_labels_BXYZ=torch.stack([s.occ_labels_XYZ for s in samples]),
        occ_mask_BXYZ=torch.stack([s.occ_mask_XYZ for s in samples]),
        ego_future_BT2=torch.stack([s.ego_future_T2 for s in samples]),
        future_valid_BT=torch.stack([s.future_valid_T for s in samples]),
        meta_velocity_B=torch.tensor([s.meta_velocity for s in samples], dtype=torch.long),
        meta_direction_B=torch.tensor([s.meta_direction for s in samples], dtype=torch.long),
        meta_action_valid_B=torch.tensor([s.meta_action_valid for s in samples], dtype=torch.bool),
        input_ids_BL=input_ids,
        attention_mask_BL=attention,
        token_type_ids_BL=token_types,
        labels_BL=labels,
        label_weights_BL=pad_label_weights(texts),
    )
    return DrivingBatch(
        observation=observation,
        targets=targets,
        sample_tokens=[s.sample_token for s in samples],
        prompt_texts=[s.prompt_text for s in samples],
        target_texts=[s.target_text for s in samples],
        tasks=[s.task for s in samples],
    )
