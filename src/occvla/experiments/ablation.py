"""The paper's ablation as an experiment: occupancy supervision (lambda > 0 vs lambda = 0, Table 4)
crossed with the planning head's ego history (on vs off, Table 5), on one synthetic world, the same
seeds and the same optimizer-step budget for every variant.

Per seed the stages that do not depend on a switch are trained once and shared:

    vqvae, stage 1                      shared by all four variants
    stage2_occ / stage2_no_occ          lambda = occ_loss_weight / lambda = 0, both from stage 1
    stage3_{occ,no_occ}_{hist,no_hist}  use_ego_history on / off, from the matching stage 2

then each stage-3 checkpoint is evaluated on the val split, and `ablation.md` puts the four variants
side by side with `occvla.eval.compare` (mean ± sd over seeds), `ablation.json` holding the same
numbers and every run's resolved config.

    OUT/ablation_config.json     the resolved AblationConfig (written first)
    OUT/world/ OUT/prepared/     the synthetic source and its train / val splits
    OUT/seed_S/<run>/            training runs (checkpoints, logs, config.json)
    OUT/seed_S/eval/<variant>/   `occvla eval` outputs
    OUT/ablation.json, OUT/ablation.md   written last, atomically: without them the run is unfinished

Re-running with the same config reuses every finished run and evaluation (a run is finished when its
newest checkpoint is at max_steps and holds the same resolved config) and resumes an interrupted one.

Sizing (measured on this project's shared 2-core CPU, tiny preset, global batch 4 = 2 x 2, 112-px views,
OMP threads = 2; benchmarks/bench_demo.py's numbers, load ~4.5: VQ-VAE 9.5 s, stage 1 4.7 s, stage 2
9.8 s, stage 3 2.6 s per optimizer step; on a quiet machine about a third of that). A seed costs
    K_vq x t_vq + K_1 x t_1 + 2 K_2 x t_2 + 4 K_3 x t_3 + 4 evaluations (+ the stage-3 meta-action caches).
The `small` experiment, sized to run in well under an hour on this machine when it is not shared,
is (do not start it while others need the CPU):

    occvla ablation --out runs/ablation_small --scenes 6 --frames-per-scene 16 --seeds 0 1 \\
        --vqvae-steps 40 --stage1-steps 40 --stage2-steps 40 --stage3-steps 60

i.e. per seed 40 x (9.5 + 4.7 + 2 x 9.8) + 240 x 2.6 = 1976 s at load 4.5, ~660 s on a quiet machine;
two seeds ~22 min quiet.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from occvla.models.stage import Stage
from occvla.train.config import MODEL_PRESETS, TrainConfig, config_to_dict

CONFIG_FILE = "ablation_config.json"
REPORT_FILE = "ablation.md"
JSON_FILE = "ablation.json"
WORLD_DIR = "world"
PREPARED_DIR = "prepared"
EVAL_DIR = "eval"


@dataclass(frozen=True)
class AblationConfig:
    scenes: int = 6
    frames_per_scene: int = 16  # the 2 s history + 3 s future window leaves frames_per_scene - 10 frames
    image_size: int = 112  # the tiny preset's view size
    world_seed: int = 0  # one synthetic world for every seed and variant
    seeds: tuple[int, ...] = (0, 1)  # training seeds (weights init and data order)
    model_preset: str = "tiny"
    vqvae_steps: int = 40
    stage1_steps: int = 40
    stage2_steps: int = 40
    stage3_steps: int = 60
    global_batch_size: int = 4
    micro_batch_size: int = 2
    occ_loss_weight: float = 1.0  # lambda of the "with occupancy" variants (the paper's)
    eval_max_frames: int = 0  # 0: the whole val split
    eval_max_questions: int = 16
    workers: int = 1  # synth processes (the output does not depend on it)

    def __post_init__(self) -> None:
        owner = "AblationConfig"
        for name in ("scenes", "frames_per_scene", "image_size", "vqvae_steps", "stage1_steps", "stage2_steps",
                     "stage3_steps", "global_batch_size", "micro_batch_size", "workers"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{owner}.{name} must be a positive int, got {value!r}")
        for name in ("world_seed", "eval_max_frames", "eval_max_questions"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{owner}.{name} must be a non-negative int, got {value!r}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in self.seeds):
            raise ValueError(f"{owner}.seeds must be distinct non-negative ints (at least one), got {self.seeds!r}")
        if self.model_preset not in MODEL_PRESETS:
            raise ValueError(f"{owner}.model_preset must be one of {', '.join(MODEL_PRESETS)}, got {self.model_preset!r}")
        if not isinstance(self.occ_loss_weight, (int, float)) or not 0 < self.occ_loss_weight < float("inf"):
            raise ValueError(f"{owner}.occ_loss_weight must be a positive finite number (the 'on' lambda), "
                             f"got {self.occ_loss_weight!r}")
        if self.global_batch_size % self.micro_batch_size:
            raise ValueError(f"{owner}.global_batch_size ({self.global_batch_size}) must be a multiple of "
                             f"micro_batch_size ({self.micro_batch_size})")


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


@dataclass(frozen=True)
class RunSpec:
    """One training run of the plan: `overrides` are `occvla train --set` items on the preset's stage config."""

    seed: int
    name: str  # its folder under OUT/seed_S/
    stage: Stage
    data: Path
    overrides: tuple[str, ...]
    label: str  # what the progress line says


def seed_dir(out: Path, seed: int) -> Path:
    return Path(out) / f"seed_{seed}"


def eval_dir(out: Path, seed: int, variant: Variant) -> Path:
    return seed_dir(out, seed) / EVAL_DIR / variant.key


def _common_overrides(config: AblationConfig, seed: int, steps: int) -> tuple[str, ...]:
    """The budget every run of a seed shares; one checkpoint at the end, validation once at the end."""
    return (f"max_steps={steps}", f"global_batch_size={config.global_batch_size}",
            f"micro_batch_size={config.micro_batch_size}", f"seed={seed}", f"checkpoint_every={steps}",
            "keep_last=1", "val_every=0", "val_batches=1", f"optim.warmup_steps={max(1, steps // 10)}")


def plan_runs(out: Path, config: AblationConfig) -> list[RunSpec]:
    """Every training run, in dependency order; init_from / vqvae_from are absolute so each run's
    lineage (the report's occupancy column) reads the same from anywhere."""
    out = Path(out).resolve()
    prepared, occ3d = out / PREPARED_DIR, out / WORLD_DIR / "occ3d"
    runs: list[RunSpec] = []
    for seed in config.seeds:
        base = seed_dir(out, seed)
        common = functools.partial(_common_overrides, config, seed)
        runs.append(RunSpec(seed, "vqvae", Stage.VQVAE, occ3d, common(config.vqvae_steps), "VQ-VAE (shared)"))
        runs.append(RunSpec(seed, "stage1", Stage.DRIVING_FINETUNE, prepared, common(config.stage1_steps),
                            "stage 1 (shared)"))
        for occupancy in (True, False):
            weight = config.occ_loss_weight if occupancy else 0.0
            name = Variant(occupancy, True).stage2_run
            runs.append(RunSpec(seed, name, Stage.JOINT_OCC_LANGUAGE, prepared, common(config.stage2_steps) + (
                f"init_from={base / 'stage1'}", f"vqvae_from={base / 'vqvae'}", f"occ_loss_weight={weight}"),
                f"stage 2, lambda {weight:g}"))
        for variant in VARIANTS:
            runs.append(RunSpec(seed, variant.stage3_run, Stage.PLANNING_HEAD, prepared, common(config.stage3_steps) + (
                f"init_from={base / variant.stage2_run}", f"use_ego_history={str(variant.ego_history).lower()}"),
                f"stage 3, {'with' if variant.occupancy else 'without'} occupancy, "
                f"{'with' if variant.ego_history else 'without'} ego history"))
    return runs


def resolved_run_config(config: AblationConfig, spec: RunSpec) -> TrainConfig:
    from occvla.train.stages import resolve_config

    return resolve_config(config.model_preset, spec.stage, list(spec.overrides))


def _finished(run_dir: Path, resolved: dict) -> bool:
    """The run's newest checkpoint is at max_steps and was written with exactly this config."""
    from occvla.train import checkpoint as ckpt

    checkpoints = ckpt.list_checkpoints(run_dir / ckpt.CHECKPOINTS_DIR)
    if not checkpoints or checkpoints[-1][0] != resolved["max_steps"]:
        return False
    return ckpt.load_trainer_state(checkpoints[-1][1]).config == resolved


def train_run(out: Path, config: AblationConfig, spec: RunSpec) -> str:
    """Train one planned run (or reuse it when finished); -> a one-line summary."""
    from occvla.train.loop import RESOLVED_CONFIG_FILE, train
    from occvla.train.stages import build_task

    run_dir = seed_dir(out, spec.seed) / spec.name
    train_config = resolved_run_config(config, spec)
    resolved = config_to_dict(train_config)
    if _finished(run_dir, resolved):
        return "reused (finished with the same config)"
    saved = run_dir / RESOLVED_CONFIG_FILE
    if saved.is_file() and json.loads(saved.read_text()) != resolved:
        raise ValueError(f"{run_dir}: holds a run with another config (pass overwrite to start the ablation afresh)")
    result = train(train_config, functools.partial(build_task, data=spec.data), run_dir, resume="latest",
                   progress=False)
    losses = result.train_losses
    if not losses:
        return f"{result.final_step} steps"
    return f"{result.final_step} steps, loss {losses[min(losses)]:.4g} -> {losses[max(losses)]:.4g}"


def evaluate_variant(out: Path, config: AblationConfig, seed: int, variant: Variant) -> str:
    from occvla.eval.evaluate import METRICS_FILE, EvalConfig, evaluate
    from occvla.eval.trained_model import load_trained_model

    val = Path(out) / PREPARED_DIR / "val"
    target = eval_dir(out, seed, variant)
    trained = load_trained_model(seed_dir(out, seed) / variant.stage3_run, split_dir=val)
    metrics = target / METRICS_FILE
    if metrics.is_file() and json.loads(metrics.read_text()).get("checkpoint") == str(trained.checkpoint):
        return "reused (evaluated this checkpoint)"
    eval_config = EvalConfig(max_frames=config.eval_max_frames, max_questions=config.eval_max_questions,
                             num_pictures=0, progress=False)
    results = evaluate(trained, val, target, eval_config, title=f"Ablation variant {variant.key}, seed {seed}",
                       overwrite=True)
    s = results.scalars()
    shown = (("L2 avg ST-P3", "l2_mean_upto_avg_m"), ("meta overall %", "meta_overall_acc_pct"),
             ("mIoU %", "occ_miou_pct"))
    return ", ".join(f"{name} {s[key]:.3g}" for name, key in shown if key in s)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _prepare_world(out: Path, config: AblationConfig) -> str:
    from occvla.data.prepare import PrepareSources, prepare_split
    from occvla.sim.synth import SynthConfig, synthesize

    world, root = out / WORLD_DIR, out / PREPARED_DIR
    if not (world / "occ3d").is_dir():
        shutil.rmtree(world, ignore_errors=True)  # synthesize writes atomically; a leftover is partial
        synthesize(SynthConfig(out=world, scenes=config.scenes, frames_per_scene=config.frames_per_scene,
                               image_size=config.image_size, seed=config.world_seed, workers=config.workers),
                   progress=False)
    frames = {}
    sources = PrepareSources.synthetic(world)
    for split in ("train", "val"):
        if (root / split).is_dir():  # prepare_split writes atomically: a present split is complete
            frames[split] = "reused"
            continue
        tokenizer_from = root / "train" / "tokenizer" if split == "val" else None
        frames[split] = prepare_split(sources, split, root / split, tokenizer_from=tokenizer_from)["num_frames"]
    return f"train {frames['train']} frames, val {frames['val']} frames"


def run_ablation(out: Path, config: AblationConfig, overwrite: bool = False,
                 echo: Callable[[str], None] = print) -> dict:
    """The whole experiment; -> the content of ablation.json."""
    from occvla.experiments.ablation_report import render_ablation

    out = Path(out)
    config_path = out / CONFIG_FILE
    wanted = json.dumps(asdict(config), indent=1)
    if out.exists() and any(out.iterdir()):
        same = config_path.is_file() and config_path.read_text() == wanted
        if overwrite:
            shutil.rmtree(out)
        elif not same:
            raise FileExistsError(f"{out}: not empty and not an ablation with this config "
                                  f"(pass --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(config_path, wanted)
    for stale in (out / JSON_FILE, out / REPORT_FILE):
        stale.unlink(missing_ok=True)  # a re-run's report is written anew at the end

    runs = plan_runs(out, config)
    steps: list[tuple[str, Callable[[], str]]] = [("world: synth + prepare", lambda: _prepare_world(out, config))]
    steps += [(f"seed {r.seed}: {r.label} -> seed_{r.seed}/{r.name}", functools.partial(train_run, out, config, r))
              for r in runs]
    steps += [(f"seed {s}: eval {v.key}", functools.partial(evaluate_variant, out, config, s, v))
              for s in config.seeds for v in VARIANTS]
    t_all = time.perf_counter()
    for number, (label, step) in enumerate(steps, start=1):
        echo(f"[{number}/{len(steps)}] {label} ...")
        t0 = time.perf_counter()
        summary = step()
        echo(f"[{number}/{len(steps)}] {label} done in {time.perf_counter() - t0:.1f} s: {summary}")
    content, markdown = render_ablation(out, config, runs)
    write_atomic(out / JSON_FILE, json.dumps(content, indent=1, allow_nan=False))
    write_atomic(out / REPORT_FILE, markdown)
    echo(f"ablation finished in {time.perf_counter() - t_all:.1f} s; report: {out / REPORT_FILE}")
    return content
