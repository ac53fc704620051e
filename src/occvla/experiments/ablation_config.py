"""The ablation's settings (`occvla ablation`; see `ablation.py`) and its four variants. No heavy
imports: `occvla ablation --help` reads the defaults from here. The fields stay flat: they are the
CLI's flags, and `ablation_config.json` (a re-run reuses a folder whose file is the same) spells them.
A file written before a field existed reads with `WRITTEN_BEFORE` (`read_written_config`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from occvla.config_validation import (
    enum_member,
    fraction,
    int_in_range,
    non_negative_int,
    positive_int,
    positive_number,
)
from occvla.experiments.demo_config import ROUTE_FRAMES_MAX
from occvla.experiments.pipeline_config import ZERO_LR_NOTE, base_vqvae, check_base, shipped_base
from occvla.models.presets import ModelPreset


@dataclass(frozen=True)
class AblationConfig:
    scenes: int = 24
    # Every key frame is prepared; frames_per_scene - 6 of a scene have the 3 s future that planning
    # L2 and a meta-action label need.
    frames_per_scene: int = 16
    image_size: int = 112  # the tiny preset's view size
    world_seed: int = 0  # one synthetic world for every seed and variant
    # synth's world version (1: the rule world the ablation has run on so far; 2: the causal world of
    # issue 24, where the closed-loop routes are drawn).
    world_version: int = 1
    # Training seeds (weights init and data order): five, so that a per-seed paired difference has a
    # spread to be judged against.
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    model_preset: ModelPreset = ModelPreset.TINY
    vqvae_steps: int = 40
    # From the base (stage 1 fine-tunes a VLM that already writes the world's text): half the
    # random-start budget of stage 1, and stage 2 a third of it, so 5 seeds fit about an hour of CPU.
    stage1_steps: int = 150
    stage2_steps: int = 50
    # The planning head alone on the frozen VLM's cached outputs (~20 ms a step): the demo's budget. At
    # 100 steps and 1e-3 (session 5's run) its val L2 was still above constant velocity.
    stage3_steps: int = 1500
    stage3_lr: float = 2e-3
    # Peak learning rates of the text stages (0: the named stage config's) and the CoT repeats of
    # stages 1-2: the demo's recipe for the random-initialised presets, spelled out so a run can vary it.
    stage1_lr: float = 1e-3
    stage2_lr: float = 1e-3
    cot_repeats: int = 8
    global_batch_size: int = 4
    micro_batch_size: int = 2
    occ_loss_weight: float = 1.0  # lambda of the "with occupancy" variants (the paper's)
    eval_max_frames: int = 0  # 0: the whole val split
    eval_max_questions: int = 32
    workers: int = 1  # synth processes (the output does not depend on it)
    # Where every seed's stage 1 starts (`backbone_dir`) and whose VQ-VAE stage 2 decodes through
    # (`vqvae_from`); the splits are tokenized with its tokenizer and no VQ-VAE is trained (vqvae_steps
    # unused). Default: the shipped base/tiny-synthetic. None: every seed from random weights.
    base: str | None = field(default_factory=shipped_base)
    # Closed loop per evaluation (issue 25 item 6): `drive_routes` routes of the causal world
    # `drive_world_seed` (held out: never the ablation's world seed), each `drive_route_frames` logged
    # steps, cut at `drive_max_steps` closed-loop steps of 0.5 s; 0 routes: no closed loop (the
    # non-reactive PDMS / EPDMS of the val predictions are scored either way). The demo's sizes: about
    # 1-2 s a model step on the 2-core CPU, so ~1 min per evaluation (20 in the default ablation).
    drive_routes: int = 3
    drive_route_frames: int = 16
    drive_max_steps: int = 16
    drive_world_seed: int = 101

    def __post_init__(self) -> None:
        owner = "AblationConfig"
        for name in ("scenes", "frames_per_scene", "image_size", "vqvae_steps", "stage1_steps", "stage2_steps",
                     "stage3_steps", "global_batch_size", "micro_batch_size", "workers", "cot_repeats"):
            positive_int(owner, name, getattr(self, name))
        for name in ("stage1_lr", "stage2_lr", "stage3_lr"):
            fraction(owner, name, getattr(self, name), ZERO_LR_NOTE)
        for name in ("world_seed", "eval_max_frames", "eval_max_questions", "drive_routes", "drive_world_seed"):
            non_negative_int(owner, name, getattr(self, name))
        if self.world_version not in (1, 2):
            raise ValueError(f"{owner}.world_version must be 1 or 2, got {self.world_version!r}")
        int_in_range(owner, "drive_route_frames", self.drive_route_frames, 1, ROUTE_FRAMES_MAX)
        positive_int(owner, "drive_max_steps", self.drive_max_steps)
        if self.drive_routes and self.drive_world_seed == self.world_seed:
            raise ValueError(f"{owner}.drive_world_seed must differ from world_seed ({self.world_seed}): the "
                             "closed-loop routes are held out from the world the variants train on")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"{owner}.seeds must be distinct non-negative ints (at least one), got {self.seeds!r}")
        for i, seed in enumerate(self.seeds):
            non_negative_int(owner, f"seeds[{i}]", seed)
        # A name ("tiny", the CLI's flag) is taken for its member.
        object.__setattr__(self, "model_preset", enum_member(owner, "model_preset", self.model_preset, ModelPreset))
        positive_number(owner, "occ_loss_weight", self.occ_loss_weight)  # the 'on' lambda
        check_base(owner, self.base)
        if self.global_batch_size % self.micro_batch_size:
            raise ValueError(f"{owner}.global_batch_size ({self.global_batch_size}) must be a multiple of "
                             f"micro_batch_size ({self.micro_batch_size})")


    @property
    def base_vqvae(self) -> Path | None:
        return base_vqvae(self.base)

    @property
    def drive_settings(self) -> dict:
        """What an evaluation's closed loop was driven with (its record of reuse; {} for no closed loop)."""
        if not self.drive_routes:
            return {}
        return {"routes": self.drive_routes, "route_frames": self.drive_route_frames,
                "max_steps": self.drive_max_steps, "world_seed": self.drive_world_seed}


# Fields an ablation_config.json may lack because it was written before they existed, with the value
# that folder ran with: every ablation before `world_version` ran on world 1 (never the current
# default, which the next base may change). The drive settings take the current defaults: they change
# no trained run, only what is measured on top (each evaluation's scores record their own settings).
WRITTEN_BEFORE = {"world_version": 1}
_MEASURED_ONLY = ("drive_routes", "drive_route_frames", "drive_max_steps", "drive_world_seed")


def read_written_config(path: Path) -> dict:
    """An ablation_config.json as the current AblationConfig would write it (missing fields filled as
    `WRITTEN_BEFORE` says); unknown fields are refused by name."""
    written = json.loads(Path(path).read_text())
    known = AblationConfig.__dataclass_fields__
    unknown = sorted(set(written) - set(known))
    if unknown:
        raise ValueError(f"{path}: unknown AblationConfig field(s) {', '.join(unknown)}")
    filled = {**WRITTEN_BEFORE, **{k: known[k].default for k in _MEASURED_ONLY}, **written}
    missing = sorted(set(known) - set(filled))
    if missing:
        raise ValueError(f"{path}: lacks AblationConfig field(s) {', '.join(missing)}")
    return filled


@dataclass(frozen=True)
class Variant:
    occupancy: bool  # stage 2 with lambda > 0
    ego_history: bool  # the planning head reads the ego history

    @property
    def key(self) -> str:
        return f"{'occ' if self.occupancy else 'no_occ'}_{'hist' if self.ego_history else 'no_hist'}"

    @property
    def stage2_run(self) -> str:
        return f"stage2_{'occ' if self.occupancy else 'no_occ'}"

    @property
    def stage3_run(self) -> str:
        return f"stage3_{self.key}"


# The paper's full model first, then what each switch removes.
VARIANTS: tuple[Variant, ...] = (Variant(True, True), Variant(True, False), Variant(False, True), Variant(False, False))
