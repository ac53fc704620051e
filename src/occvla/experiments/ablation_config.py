"""The ablation's settings (`occvla ablation`; see `ablation.py`) and its four variants. No heavy
imports: `occvla ablation --help` reads the defaults from here. The fields stay flat: they are the
CLI's flags, and `ablation_config.json` (a re-run reuses a folder whose file is the same) spells them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from occvla.config_validation import enum_member, fraction, non_negative_int, positive_int, positive_number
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

    def __post_init__(self) -> None:
        owner = "AblationConfig"
        for name in ("scenes", "frames_per_scene", "image_size", "vqvae_steps", "stage1_steps", "stage2_steps",
                     "stage3_steps", "global_batch_size", "micro_batch_size", "workers", "cot_repeats"):
            positive_int(owner, name, getattr(self, name))
        for name in ("stage1_lr", "stage2_lr", "stage3_lr"):
            fraction(owner, name, getattr(self, name), ZERO_LR_NOTE)
        for name in ("world_seed", "eval_max_frames", "eval_max_questions"):
            non_negative_int(owner, name, getattr(self, name))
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
