"""The demo's settings (`occvla demo`), grouped: the world, one budget per stage, the batch, the
evaluation. No heavy imports: `occvla demo --help` reads the defaults from here."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from occvla.config_validation import int_in_range, non_negative_int, positive_int
from occvla.experiments.pipeline_config import (
    SHIPPED_BASE,
    BatchConfig,
    EvalSettings,
    StageBudget,
    WorldConfig,
    base_vqvae,
    check_base,
    shipped_base,
)

__all__ = ["NO_VISUAL_KEY", "SHIPPED_BASE", "STAGE_DIRS", "STAGE_KEYS", "DemoConfig", "DemoDriveSettings"]

# Stage keys in the order the demo trains them, and each one's run folder under OUT/.
STAGE_KEYS = ("vqvae", "1", "2", "3")
# The control beside stage 3: the same stage 3 (stage 3's budget) with a head that does not read the
# pooled visual vector (experiments/visual_control.py); its run folder is listed with the stages'.
NO_VISUAL_KEY = "3 without visual"
STAGE_DIRS = {"vqvae": "vqvae", "1": "stage1", "2": "stage2", "3": "stage3", NO_VISUAL_KEY: "stage3_no_visual"}


ROUTE_FRAMES_MAX = 40  # a route covers at most its scene's 40 logged steps (drive.routes.SCENE_FRAMES)


@dataclass(frozen=True)
class DemoDriveSettings:
    """The demo's closed-loop phase (issue 25 item 6): `routes` held-out routes of the causal world
    `world_seed`, each `route_frames` logged steps long and cut at `max_steps` closed-loop steps of
    0.5 s, driven by the expert, constant velocity, the AD-MLP (fitted on the demo's train split) and
    the trained stage-3 model. 0 routes: the phase is skipped. Sized for <= ~90 s on 2 cores: the
    model's step (render 0.12 s + CoT generation and planning head 0.95 s) measured 1.1 s in the micro
    demo on the 2-core CPU beside a training run, the three other policies ~0.1 s a step together, so
    3 routes x at most 16 steps is ~55 s of model and ~15 s of the rest (a full demo's own model may
    generate longer CoTs: up to ~2 s a step, ~100 s)."""

    routes: int = 3
    route_frames: int = 16
    max_steps: int = 16
    world_seed: int = 101  # held out: the demo trains on world.seed

    def check(self, owner: str, train_seed: int) -> None:
        non_negative_int(owner, "routes", self.routes)
        int_in_range(owner, "route_frames", self.route_frames, 1, ROUTE_FRAMES_MAX)
        positive_int(owner, "max_steps", self.max_steps)
        non_negative_int(owner, "world_seed", self.world_seed)
        if self.routes and self.world_seed == train_seed:
            raise ValueError(f"{owner}.world_seed must differ from the world the demo trains on (seed {train_seed}): "
                             "closed-loop routes are held out")


@dataclass(frozen=True)
class DemoConfig:
    """Defaults sized to finish in < 10 minutes on a 2-core CPU (README's "Measured numbers" has what a
    run of them took and scored). Steps and learning rates are per stage: the tiny preset is
    random-initialised, so the text stages get more than the paper's rate for fine-tuning a pretrained
    VLM (1e-4), and step costs differ several-fold. The text base trains and the CoT is listed 8 times
    because without them no generated CoT ended in a parsable meta action (each began with the
    commonest QA answer); with them every one does.

    One seed, `world.seed`, draws the world and every stage's weights and data order.

    `base` (default: the shipped base/tiny-synthetic) is where stage 1 starts (`backbone_dir`) and the
    VQ-VAE stage 2 decodes through (`vqvae_from`), as the paper starts from PaliGemma2 and OccWorld's
    VQ-VAE: the VQ-VAE is then not trained here and the splits are tokenized with the base's tokenizer.
    None: everything from random weights (the VQ-VAE trained for `vqvae.steps`)."""

    # The causal world (issue 24): its decisions are drawn in the cameras. 18 scenes, 10 of them val: the
    # 8 train scenes of the earlier demo, and 100 labelled val frames, the fewest that can tell 3 predicted
    # actions from 1 or a 15-point margin from noise (the evaluation scores more frames than stages 1-2 train on).
    world: WorldConfig = field(default_factory=lambda: WorldConfig(scenes=18, val_fraction=0.55, world_version=2))
    steps_per_stage: int = 0  # 0: each stage's budget below; N > 0: every stage trains N steps
    # Peak learning rates; 0 keeps the named stage config's (occvla.train.stages: VQ-VAE and stage 3 1e-3).
    vqvae: StageBudget = field(default_factory=lambda: StageBudget(steps=20))
    # Text from scratch (the paper's fine-tuning 1e-4 barely moved it; 3e-3 ended higher).
    stage1: StageBudget = field(default_factory=lambda: StageBudget(steps=200, lr=1e-3))
    stage2: StageBudget = field(default_factory=lambda: StageBudget(steps=40, lr=1e-3))
    # The planning head alone, on the frozen VLM's cached outputs (plan_cache.FeatureCache): a step is
    # ~20 ms, so it gets what an MLP on ~60 frames needs. Measured on the demo world (issue 13, real head
    # offline on the cached features, 5 seeds, ST-P3 L2 on the 20 val frames): 40 steps at 1e-3 stayed
    # at constant velocity (1.8 m); 1000 at 1e-3 0.69 m, 1500 at 2e-3 0.59 m (worst seed 0.63 m). The
    # whole demo with these: 0.657 m against constant velocity 1.819 m and AD-MLP 0.810 m, stage 3 51 s.
    stage3: StageBudget = field(default_factory=lambda: StageBudget(steps=1500, lr=2e-3))
    # Stages 1 and 2 list each frame's one CoT this many times beside its 8 questions: at 1 the tiny
    # model learned the answers but started every CoT with the commonest answer ("no").
    cot_repeats: int = 8
    model_preset: str = "tiny"
    base: str | None = field(default_factory=shipped_base)
    batch: BatchConfig = field(default_factory=BatchConfig)
    eval: EvalSettings = field(default_factory=EvalSettings)
    drive: DemoDriveSettings = field(default_factory=DemoDriveSettings)

    def __post_init__(self) -> None:
        owner = "DemoConfig"
        self.world.check(f"{owner}.world")
        for key in STAGE_KEYS:
            self._budget(key).check(f"{owner}.{STAGE_DIRS[key]}")
        self.batch.check(f"{owner}.batch")
        self.eval.check(f"{owner}.eval")
        self.drive.check(f"{owner}.drive", self.world.seed)
        non_negative_int(owner, "steps_per_stage", self.steps_per_stage)
        positive_int(owner, "cot_repeats", self.cot_repeats)
        check_base(owner, self.base)

    @property
    def base_vqvae(self) -> Path | None:
        return base_vqvae(self.base)

    def _budget(self, stage_key: str) -> StageBudget:
        return {"vqvae": self.vqvae, "1": self.stage1, "2": self.stage2, "3": self.stage3}[stage_key]

    def budget(self, stage_key: str) -> StageBudget:
        """A stage's ("vqvae", "1", "2", "3") steps (steps_per_stage when set) and peak learning rate."""
        own = self._budget(stage_key)
        return StageBudget(steps=self.steps(stage_key), lr=own.lr) if self.steps_per_stage else own

    def steps(self, stage_key: str) -> int:
        """Optimizer steps of a stage ("vqvae", "1", "2", "3")."""
        return self.steps_per_stage or self._budget(stage_key).steps

    def lr(self, stage_key: str) -> float:
        """Peak learning rate of a stage; 0 = the named stage config's."""
        return self._budget(stage_key).lr
