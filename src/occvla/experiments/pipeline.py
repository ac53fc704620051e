"""The experiment pipeline the demo (`demo.py`) and the ablation (`ablation.py`) both run:

    world (synth) -> prepare (train + val) -> stages (typed TrainConfigs) -> eval -> report helpers

Each step is one function on typed settings (`pipeline_config.py`); the callers decide the folder
layout above `OUT/world/` and `OUT/prepared/`, which stages to train, and what their report says.
A stage's TrainConfig is the named stage config (`occvla.train.stages`) with the pipeline's budget
applied by `dataclasses.replace`, so no caller writes `--set key=value` strings.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.data.dataset import DrivingDataset
from occvla.data.dataset_options import TextTask
from occvla.data.prepare import PrepareSources, prepare_split
from occvla.data.tokenizer import TOKENIZER_DIRNAME
from occvla.eval.baselines import BaselineL2, planning_baselines
from occvla.eval.evaluate import EvalConfig, evaluate
from occvla.eval.results import EvalResults
from occvla.eval.trained_model import TrainedModel, dataset_config_for, load_trained_model
from occvla.experiments.base_stream import STREAM_DIR
from occvla.experiments.pipeline_config import BatchConfig, EvalSettings, StageBudget, WorldConfig
from occvla.models.config import OccVLAConfig
from occvla.models.stage import Stage
from occvla.sim.synth import SynthConfig, synthesize
from occvla.train.config import TrainConfig
from occvla.train.loop import TrainResult
from occvla.train.stages import resolve_config

WORLD_DIR = "world"
PREPARED_DIR = "prepared"
EVAL_DIR = "eval"
SPLITS = ("train", "val")
# Validation scalars worth a line in a summary (the run's metrics log holds them all).
_SUMMARY_SUFFIXES = ("loss", "miou_pct", "l2_mean_upto_avg_m", "l2_at_avg_m", "overall_acc_pct", "unparsed_pct")


# ---- world and prepared splits ------------------------------------------------------------------------

def synth_world(world_dir: Path, world: WorldConfig) -> dict | None:
    """Write the synthetic world into `world_dir`; -> synth's meta record, or None when a finished
    world is already there (synthesize writes atomically, so a present occ3d/ is complete and any
    other leftover is partial)."""
    world_dir = Path(world_dir)
    if (world_dir / "occ3d").is_dir():
        return None
    shutil.rmtree(world_dir, ignore_errors=True)
    return synthesize(SynthConfig(out=world_dir, scenes=world.scenes, frames_per_scene=world.frames_per_scene,
                                  image_size=world.image_size, seed=world.seed, workers=world.workers,
                                  world_version=world.world_version, val_fraction=world.val_fraction),
                      progress=False)


def world_counts(meta: dict | None) -> str:
    """synth's counts as one line ("reused" for a world found finished)."""
    if meta is None:
        return "reused"
    return ", ".join(f"{k} {v}" for k, v in meta.get("counts", {}).items())


def prepare_world(world_dir: Path, prepared_dir: Path, tokenizer_from: Path | None = None) -> str:
    """Prepare the train and val splits of the synthetic world (val tokenized with train's tokenizer;
    train with `tokenizer_from`'s when given: a base model's vocabulary);
    a split already there is kept (prepare_split writes atomically: a present split is complete).
    -> "train N frames, val M frames"."""
    sources = PrepareSources.synthetic(Path(world_dir))
    root = Path(prepared_dir)
    frames: dict[str, int | str] = {}
    for split in SPLITS:
        if (root / split).is_dir():
            frames[split] = "reused"
            continue
        source = root / "train" / TOKENIZER_DIRNAME if split == "val" else tokenizer_from
        frames[split] = prepare_split(sources, split, root / split, tokenizer_from=source)["num_frames"]
    return f"train {frames['train']} frames, val {frames['val']} frames"


# ---- stage configs --------------------------------------------------------------------------------

def stage_config(model_preset: str, stage: Stage, budget: StageBudget, batch: BatchConfig, seed: int,
                 **fields) -> TrainConfig:
    """The named stage config of `model_preset` with a pipeline budget: `budget.steps` optimizer steps,
    its peak learning rate (0 keeps the stage's), warmup a tenth of the steps, one checkpoint and one
    validation batch at the end; `fields` (other TrainConfig fields: lineage, mixture, model switches)
    are set last."""
    named = resolve_config(model_preset, stage)
    optim = replace(named.optim, warmup_steps=max(1, budget.steps // 10), **({"lr": budget.lr} if budget.lr else {}))
    settings = dict(max_steps=budget.steps, global_batch_size=batch.global_size, micro_batch_size=batch.micro_size,
                    seed=seed, checkpoint_every=budget.steps, keep_last=1, val_every=0, val_batches=1, optim=optim)
    return replace(named, **{**settings, **fields})


def cot_mixture(cot_repeats: int) -> dict:
    """Stages 1-2 list each frame's one CoT `cot_repeats` times beside its questions (TrainConfig fields)."""
    return {"text_task_repeats": (("cot", cot_repeats),)}


def lineage(init_from: Path, vqvae_from: Path | None = None, occ_stream_from: Path | None = None) -> dict:
    """init_from / vqvae_from / occ_stream_from written absolute: a stage's lineage (the report's
    occupancy column) must not depend on the directory the run is later read from."""
    fields = {"init_from": str(Path(init_from).resolve())}
    if vqvae_from is not None:
        fields["vqvae_from"] = str(Path(vqvae_from).resolve())
    if occ_stream_from is not None:
        fields["occ_stream_from"] = str(Path(occ_stream_from).resolve())
    return fields


def base_stream(base: Path | None) -> Path | None:
    """The base's pretrained occupancy stream (experiments/base_stream.py), where it ships one."""
    return None if base is None or not (Path(base) / STREAM_DIR).is_dir() else Path(base) / STREAM_DIR


# ---- training summaries -------------------------------------------------------------------------------

def in_step_seconds(result: TrainResult) -> float:
    """Wall seconds inside optimizer steps (data + forward + backward + update), from the loop's timings."""
    t = result.times
    return sum(t.data_wait) + sum(t.forward) + sum(t.backward) + sum(t.optimizer)


def seconds_per_step(result: TrainResult) -> float:
    steps = len(result.times.forward)
    return in_step_seconds(result) / steps if steps else 0.0


LOSS_WINDOW_FRACTION = 0.1


def loss_window_means(losses: dict[int, float]) -> tuple[float, float] | None:
    """The mean training loss over the first and over the last tenth of the logged steps (at least one
    step each); None when no step ran. One step's loss is one small batch's (4 frames in the ablation), so
    first step against last step can read as a rise on a run whose loss fell by half."""
    if not losses:
        return None
    ordered = [losses[step] for step in sorted(losses)]
    window = loss_window(len(ordered))
    return sum(ordered[:window]) / window, sum(ordered[-window:]) / window


def loss_window(steps: int) -> int:
    """How many logged steps each end of `loss_window_means` averages."""
    return max(1, int(steps * LOSS_WINDOW_FRACTION))


def loss_change(result: TrainResult) -> str:
    """"loss FIRST -> LAST (...)": the windowed means of `loss_window_means`; "" when no step ran."""
    means = loss_window_means(result.train_losses)
    if means is None:
        return ""
    return (f"loss {means[0]:.4g} -> {means[1]:.4g} "
            f"(mean of the first / last {loss_window(len(result.train_losses))} steps)")


def validation_summary(validation: dict[str, float]) -> str:
    kept = {k: v for k, v in validation.items() if k == "loss" or k.endswith(_SUMMARY_SUFFIXES[1:])}
    return ", ".join(f"{k} {v:.3g}" for k, v in sorted(kept.items()))


# ---- evaluation -----------------------------------------------------------------------------------

def load_for_eval(run_dir: Path, val_dir: Path) -> TrainedModel:
    """The newest checkpoint of a stage-3 run, checked against the split it will be scored on."""
    return load_trained_model(Path(run_dir), split_dir=Path(val_dir))


def evaluate_trained(trained: TrainedModel, val_dir: Path, out_dir: Path, settings: EvalSettings, title: str,
                     overwrite: bool = False) -> EvalResults:
    config = EvalConfig(max_frames=settings.max_frames, max_questions=settings.max_questions,
                        num_pictures=settings.pictures, progress=False)
    return evaluate(trained, Path(val_dir), Path(out_dir), config, title=title, overwrite=overwrite)


def scalar_line(results: EvalResults, shown: tuple[tuple[str, str], ...]) -> str:
    """"NAME VALUE, ..." for each (name, scalar key) the evaluation measured."""
    s = results.scalars()
    return ", ".join(f"{name} {s[key]:.3g}" for name, key in shown if key in s)


def eval_frame_baselines(val_dir: Path, model_config: OccVLAConfig, tokenizer, max_frames: int) -> list[BaselineL2]:
    """The kinematic baselines on the frames the evaluation predicts: every key frame
    (cot_on_every_frame), up to `max_frames` (0: all)."""
    driving = replace(dataset_config_for(model_config, (TextTask.COT,)), cot_on_every_frame=True)
    return planning_baselines(DrivingDataset(Path(val_dir), driving, tokenizer), max_frames)


# ---- outputs ----------------------------------------------------------------------------------------

def write_json_atomic(path: Path, content: dict) -> None:
    write_text_atomic(path, json.dumps(content, indent=1))
