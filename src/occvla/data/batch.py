"""The typed model inputs (`Observation`), the labels (`Targets`) and the training batch that pairs them.

The model's inference entry points (`OccVLA.prefill`, `predict`, `generate_inputs`) take an Observation
alone; training (`OccVLA.compute_loss(observation, targets, stage)`) takes both. So inference never
fabricates a label, and a label can never leak into what inference sees.

Shape legend: B batch, V camera views (6, order `constants.CAMERA_NAMES`), C=3 colour channels,
H/W image size of the backbone, X/Y/Z the model's occupancy grid, L training text length, P prompt length.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import TypeVar

import torch

_T = TypeVar("_T")


def _map_tensors(value: _T, fn: Callable[[torch.Tensor], torch.Tensor]) -> _T:
    """A copy of a dataclass with `fn` applied to each of its tensor fields (the others are kept)."""
    mapped = {f.name: fn(getattr(value, f.name)) for f in fields(value) if isinstance(getattr(value, f.name), torch.Tensor)}
    return replace(value, **mapped)


@dataclass
class Observation:
    """What the model sees of a batch of key frames: everything known at the current time, no label.

    Images
      images_BVCHW       float32 (B, V, 3, H, W): RGB resized to the backbone's image size and
                         normalised as the backbone expects (SigLIP: (x/255 - 0.5) / 0.5 -> [-1, 1];
                         `occvla.data.processor` is the one place that does it).
    Text, generation layout (left-padded prompt only: [pad][image tokens][bos prompt \\n])
      prompt_ids_BP      int64 (B, P)
      prompt_mask_BP     int64 (B, P): 1 for real tokens.
    Ego state, current ego frame (x forward, y left), metres and seconds
      ego_history_BT2    float32 (B, 4, 2): positions at t = -2.0, -1.5, -1.0, -0.5 s, oldest first;
                         0 where history_valid_BT is False.
      history_valid_BT   bool    (B, 4): False where the scene started after that step (padding).
      velocity_B2        float32 (B, 2): current velocity, m/s, ego frame (0 at a scene's first key
                         frame, where history_valid_BT[:, -1] is False).
      acceleration_B2    float32 (B, 2): current acceleration, m/s^2, ego frame (0 without two past
                         key frames).
    """

    images_BVCHW: torch.Tensor
    prompt_ids_BP: torch.Tensor
    prompt_mask_BP: torch.Tensor
    ego_history_BT2: torch.Tensor
    history_valid_BT: torch.Tensor
    velocity_B2: torch.Tensor
    acceleration_B2: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.images_BVCHW.shape[0]

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Observation:
        return _map_tensors(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Observation:
        return _map_tensors(self, torch.Tensor.pin_memory)


@dataclass
class Targets:
    """What training and scoring compare the model against: labels, and what is built from them.

    The training-layout text lives here, not in the Observation: it is the prompt with the TARGET
    appended (teacher forcing), so it cannot be built without the label, and inference never uses it
    (it generates from `Observation.prompt_ids_BP`). The image and prompt tokens it repeats are the
    Observation's; the images themselves are not repeated.

    Occupancy (at the model's grid; pooled from the 200x200x16 label when coarser)
      occ_labels_BXYZ    int64 (B, X, Y, Z): class ids in [0, 18); 17 = free / unobserved.
      occ_mask_BXYZ      bool  (B, X, Y, Z): True where the loss/metric may look (camera mask by
                         default; all-True when the config masks nothing).
    Future ego motion, current ego frame (x forward, y left), metres
      ego_future_BT2     float32 (B, 6, 2): positions at t = +0.5 ... +3.0 s; 0 where invalid.
      future_valid_BT    bool    (B, 6): False where the scene ended before that waypoint.
    Meta-action labels (ids of `meta_action.VelocityAction` / `DirectionAction`)
      meta_velocity_B    int64 (B,)
      meta_direction_B   int64 (B,)
      meta_action_valid_B bool (B,): False where the frame has no label (too little future; the ids
                         are then the fallback's): not scored, and kept out of the planning loss.
    Text, training layout (right-padded): [image tokens][bos prompt \\n][target eos][pad]
      input_ids_BL       int64 (B, L)
      attention_mask_BL  int64 (B, L): 1 for real tokens.
      token_type_ids_BL  int64 (B, L): 0 for image + prompt (the bidirectional prefix), 1 for target.
      labels_BL          int64 (B, L): target token ids, -100 on image, prompt and padding.
      label_weights_BL   float32 (B, L) or None: each label's weight in the text loss (a weighted
                         mean; `DatasetConfig.cot_action_loss_weight`). None: the plain mean.
    """

    occ_labels_BXYZ: torch.Tensor
    occ_mask_BXYZ: torch.Tensor
    ego_future_BT2: torch.Tensor
    future_valid_BT: torch.Tensor
    meta_velocity_B: torch.Tensor
    meta_direction_B: torch.Tensor
    meta_action_valid_B: torch.Tensor
    input_ids_BL: torch.Tensor
    attention_mask_BL: torch.Tensor
    token_type_ids_BL: torch.Tensor
    labels_BL: torch.Tensor
    label_weights_BL: torch.Tensor | None = None

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Targets:
        return _map_tensors(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Targets:
        return _map_tensors(self, torch.Tensor.pin_memory)


@dataclass
class DrivingBatch:
    """One collated training / evaluation batch: the (observation, targets) pair plus bookkeeping.

    Bookkeeping (not tensors)
      sample_tokens      list[str]: nuScenes sample token of each frame.
      prompt_texts       list[str]: the prompt without image tokens.
      target_texts       list[str]: the target text (CoT ending in the meta-action line, or an answer).
      tasks              list[str]: which text task each row is ("cot", "qa", "description").
    """

    observation: Observation
    targets: Targets
    sample_tokens: list[str]
    prompt_texts: list[str]
    target_texts: list[str]
    tasks: list[str]

    @property
    def batch_size(self) -> int:
        return self.observation.batch_size

    def to(self, device: torch.device | str, non_blocking: bool = False) -> DrivingBatch:
        return replace(self, observation=self.observation.to(device, non_blocking),
                       targets=self.targets.to(device, non_blocking))

    def pin_memory(self) -> DrivingBatch:
        """Called by DataLoader(pin_memory=True) on custom batch types."""
        return replace(self, observation=self.observation.pin_memory(), targets=self.targets.pin_memory())
