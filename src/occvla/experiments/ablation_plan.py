"""The ablation's training plan: every run of every seed as a typed TrainConfig, in dependency order,
and where each run and evaluation lives under OUT/ (see `ablation.py`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

from occvla.experiments.ablation_config import VARIANTS, AblationConfig, Variant
from occvla.experiments.pipeline import EVAL_DIR, PREPARED_DIR, WORLD_DIR, cot_mixture, lineage, stage_config
from occvla.experiments.pipeline_config import BatchConfig, StageBudget
from occvla.models.stage import Stage
from occvla.train.config import TrainConfig


@dataclass(frozen=True)
class RunSpec:
    """One training run of the plan."""

    seed: int
    name: str  # its folder under OUT/seed_S/
    data: Path
    config: TrainConfig
    label: str  # what the progress line says
    # A stage-3 sibling from the same stage 2 whose cache of predicted meta actions this run may start
    # from: the VLM (and so the cache) is the same, only the planning head differs. The trainer still
    # checks the cache's source fingerprint against this run's init_from, so it can never go stale.
    plan_cache_from: str | None = None

    @property
    def stage(self) -> Stage:
        return self.config.stage

    @property
    def switches(self) -> tuple[str, ...]:
        """The ablation switches this run sets, as `key=value` (the report's Runs table)."""
        c = self.config
        shown = (f"occ_loss_weight={c.occ_loss_weight}",) if c.occ_loss_weight is not None else ()
        if c.use_ego_history is not None:
            shown += (f"use_ego_history={str(c.use_ego_history).lower()}",)
        return shown


def seed_dir(out: Path, seed: int) -> Path:
    return Path(out) / f"seed_{seed}"


def eval_dir(out: Path, seed: int, variant: Variant) -> Path:
    return seed_dir(out, seed) / EVAL_DIR / variant.key


def _run_config(config: AblationConfig, seed: int, stage: Stage, steps: int, lr: float = 0.0, **fields) -> TrainConfig:
    """The budget every run of a seed shares (one checkpoint and one validation at the end), then `fields`."""
    batch = BatchConfig(global_size=config.global_batch_size, micro_size=config.micro_batch_size)
    return stage_config(config.model_preset, stage, StageBudget(steps=steps, lr=lr), batch, seed, **fields)


def plan_runs(out: Path, config: AblationConfig) -> list[RunSpec]:
    """Every training run, in dependency order; init_from / vqvae_from are absolute so each run's
    lineage (the report's occupancy column) reads the same from anywhere. With a base, no VQ-VAE
    run: stage 1 starts from the base's backbone and stage 2 decodes through the base's VQ-VAE."""
    out = Path(out).resolve()
    prepared, occ3d = out / PREPARED_DIR, out / WORLD_DIR / "occ3d"
    text = cot_mixture(config.cot_repeats)
    runs: list[RunSpec] = []
    start = {} if config.base is None else {"backbone_dir": str(Path(config.base).resolve())}
    for seed in config.seeds:
        base = seed_dir(out, seed)
        run = functools.partial(_run_config, config, seed)
        if config.base_vqvae is None:
            runs.append(RunSpec(seed, "vqvae", occ3d, run(Stage.VQVAE, config.vqvae_steps), "VQ-VAE (shared)"))
        vqvae = base / "vqvae" if config.base_vqvae is None else config.base_vqvae.resolve()
        runs.append(RunSpec(seed, "stage1", prepared, run(Stage.DRIVING_FINETUNE, config.stage1_steps,
                                                          config.stage1_lr, **text, **start), "stage 1 (shared)"))
        for occupancy in (True, False):
            weight = config.occ_loss_weight if occupancy else 0.0
            stage2 = run(Stage.JOINT_OCC_LANGUAGE, config.stage2_steps, config.stage2_lr, **text,
                         **lineage(base / "stage1", vqvae_from=vqvae), occ_loss_weight=weight)
            runs.append(RunSpec(seed, Variant(occupancy, True).stage2_run, prepared, stage2,
                                f"stage 2, lambda {weight:g}"))
        for variant in VARIANTS:
            sibling = None if variant.ego_history else Variant(variant.occupancy, True).stage3_run
            stage3 = run(Stage.PLANNING_HEAD, config.stage3_steps, config.stage3_lr, **lineage(base / variant.stage2_run),
                         use_ego_history=variant.ego_history)
            runs.append(RunSpec(seed, variant.stage3_run, prepared, stage3,
                                f"stage 3, {'with' if variant.occupancy else 'without'} occupancy, "
                                f"{'with' if variant.ego_history else 'without'} ego history", plan_cache_from=sibling))
    return runs
