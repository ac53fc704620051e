"""The typed settings the experiment pipeline (`pipeline.py`) takes: the synthetic world, one stage's
budget, the evaluation. Plain frozen dataclasses with no heavy imports, so a CLI can read their
defaults for `--help` without loading torch."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from occvla.config_validation import fraction, non_negative_int, positive_int

# What a peak learning rate of 0 means (the named stage config's is kept), in the messages that refuse one.
ZERO_LR_NOTE = " (0: the stage's default)"
# The base shipped with the project (base/tiny-synthetic: the synthetic world's "PaliGemma2" and
# "OccWorld"), found beside the source tree of a clone or an editable install. The demo and the
# ablation start from it, as the paper starts from PaliGemma2 and OccWorld's VQ-VAE.
SHIPPED_BASE = Path(__file__).resolve().parents[3] / "base" / "tiny-synthetic"
BASE_VQVAE_DIR = "vqvae"  # the base's scene VQ-VAE run, what `vqvae_from` accepts


def shipped_base() -> str | None:
    """The default `base` of the demo and the ablation: the shipped folder where it exists."""
    return str(SHIPPED_BASE) if SHIPPED_BASE.is_dir() else None


def check_base(owner: str, base: str | None) -> None:
    """A base is a folder holding the VQ-VAE run beside the exported backbone (pretrain_base.sh's output)."""
    if base is not None and not (Path(base) / BASE_VQVAE_DIR).is_dir():
        raise ValueError(f"{owner}.base: {base} is not a base folder (no {BASE_VQVAE_DIR}/ in it); "
                         "pass a folder built by benchmarks/pretrain_base.sh, or --no-base")


def base_vqvae(base: str | None) -> Path | None:
    return None if base is None else Path(base) / BASE_VQVAE_DIR


def add_base_arguments(parser: argparse.ArgumentParser, default: str | None, base_help: str, no_base_help: str) -> None:
    """`--base DIR` (default: `default`, the shipped base where it exists) or `--no-base` (dest `base`, None)."""
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--base", default=default,
                       help=f"{base_help} (default: the shipped {default or 'base/tiny-synthetic (not found)'})")
    start.add_argument("--no-base", dest="base", action="store_const", const=None, help=no_base_help)


@dataclass(frozen=True)
class WorldConfig:
    """The procedural synthetic world (`occvla synth`) the pipeline trains and evaluates on."""

    scenes: int = 8
    # Every key frame is prepared; frames_per_scene - 6 of a scene have the 3 s future that planning
    # L2 and a meta-action label need.
    frames_per_scene: int = 16
    image_size: int = 112  # the tiny preset's view size
    seed: int = 0
    workers: int = 1  # synth processes (the output does not depend on it)
    world_version: int = 1  # synth's (1: the rule world of sessions 1-7; 2: the causal world, issue 24)
    val_fraction: float = 0.2  # synth's share of the scenes that are val

    def check(self, owner: str) -> None:
        for name in ("scenes", "frames_per_scene", "image_size", "workers"):
            positive_int(owner, name, getattr(self, name))
        fraction(owner, "val_fraction", self.val_fraction)
        non_negative_int(owner, "seed", self.seed)
        if self.world_version not in (1, 2):
            raise ValueError(f"{owner}.world_version must be 1 or 2, got {self.world_version!r}")


@dataclass(frozen=True)
class StageBudget:
    """One training stage's optimizer steps and peak learning rate (0: the named stage config's)."""

    steps: int
    lr: float = 0.0

    def check(self, owner: str) -> None:
        positive_int(owner, "steps", self.steps)
        fraction(owner, "lr", self.lr, ZERO_LR_NOTE)


@dataclass(frozen=True)
class BatchConfig:
    """Samples per optimizer step and per forward; every stage of a pipeline run uses the same."""

    global_size: int = 4
    micro_size: int = 2

    def check(self, owner: str) -> None:
        positive_int(owner, "global_size", self.global_size)
        positive_int(owner, "micro_size", self.micro_size)
        if self.global_size % self.micro_size:
            raise ValueError(f"{owner}: global_batch_size ({self.global_size}) must be a multiple of "
                             f"micro_batch_size ({self.micro_size})")


@dataclass(frozen=True)
class EvalSettings:
    """What the evaluation of a stage-3 checkpoint scores (`occvla.eval.evaluate.EvalConfig`)."""

    max_frames: int = 0  # 0: the whole val split
    max_questions: int = 64
    pictures: int = 2

    def check(self, owner: str) -> None:
        for name in ("max_frames", "max_questions", "pictures"):
            non_negative_int(owner, name, getattr(self, name))
