"""The demo's `report.md`: phase timings, the training summary, planning beside the kinematic
baselines, then the evaluation's own report (`occvla.eval.report`). Paths are written relative to the
run folder or the checkout (occvla.experiments.report_paths)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from occvla.eval.baselines import BaselineL2, render_baselines_table
from occvla.eval.report import render_eval_report
from occvla.eval.results import EvalResults
from occvla.eval.trained_model import TrainedModel
from occvla.experiments.demo_config import NO_VISUAL_KEY, STAGE_DIRS, STAGE_KEYS, DemoConfig
from occvla.experiments.demo_drive import DemoDrive, render_drive_section
from occvla.experiments.demo_targets import References, Target, render_targets
from occvla.experiments.pipeline import (
    EVAL_DIR,
    PREPARED_DIR,
    in_step_seconds,
    loss_window_means,
    validation_summary,
)
from occvla.experiments.report_paths import portable_path
from occvla.experiments.visual_control import ControlPlans
from occvla.train.loop import TrainResult

DEMO_CONFIG_FILE = "demo_config.json"
REPORT_FILE = "report.md"
PHASE_OF_STAGE = {"vqvae": "vqvae", "1": "stage 1", "2": "stage 2", "3": "stage 3",
                  NO_VISUAL_KEY: "stage 3 without visual"}
NO_VISUAL_PLANNER = "OccVLA, head without the visual vector"


@dataclass
class PhaseRecord:
    name: str
    seconds: float  # wall clock
    cpu_seconds: float  # this process's CPU time, all threads: the wall time one free core would need
    summary: str


@dataclass
class DemoState:
    out: Path
    config: DemoConfig
    phases: list[PhaseRecord] = field(default_factory=list)
    stage_results: dict[str, TrainResult] = field(default_factory=dict)  # by stage key
    eval_results: EvalResults | None = None
    trained: TrainedModel | None = None
    baselines: list[BaselineL2] = field(default_factory=list)  # on the eval's frames
    vqvae_reconstruction: tuple[int, dict[str, float]] | None = None  # the base VQ-VAE on this world
    references: References | None = None  # what needs no model, on the eval's frames
    targets: list[Target] = field(default_factory=list)
    drive: DemoDrive | None = None  # the closed-loop phase (None: skipped)
    visual_control: ControlPlans | None = None  # the head without the visual vector, on the eval's frames


def step_split(result: TrainResult, phase_seconds: float) -> tuple[float, float]:
    """(mean wall seconds per optimizer step, the phase's other seconds) from the loop's step timings."""
    steps = len(result.times.forward)
    in_steps = in_step_seconds(result)
    return (in_steps / steps if steps else 0.0), phase_seconds - in_steps


def render_demo_report(state: DemoState) -> str:
    c = state.config
    w = c.world
    lines = ["# OccVLA demo run", "",
             f"Synthetic world: {w.scenes} scenes x {w.frames_per_scene} key frames, {w.image_size}-px views, "
             f"seed {w.seed}; model preset `{c.model_preset}`; optimizer steps per stage "
             f"{', '.join(f'{k} {c.steps(k)}' for k in STAGE_KEYS)} (global batch {c.batch.global_size}). "
             f"Resolved config: `{DEMO_CONFIG_FILE}`.", "",
             "## Phases", "", "Wall seconds, and CPU seconds of this process (all threads; what one free core needs).",
             "", "| phase | wall (s) | CPU (s) | result |", "| --- | ---: | ---: | --- |"]
    lines += [f"| {p.name} | {p.seconds:.1f} | {p.cpu_seconds:.1f} | {p.summary} |" for p in state.phases]
    lines += [f"| total | {sum(p.seconds for p in state.phases):.1f} | "
              f"{sum(p.cpu_seconds for p in state.phases):.1f} | |",
              "", "## Training", "",
              "Wall seconds per optimizer step (data + forward + backward + update), and the rest of the phase "
              "(model build, stage-3 meta-action cache, validation, checkpoint): phase time at K steps is about "
              "rest + K x per step.", "",
              "| stage | run | steps | loss, first 10 % | loss, last 10 % | s / step | rest (s) | validation |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    phase_seconds = {p.name: p.seconds for p in state.phases}
    for key, result in state.stage_results.items():
        means = loss_window_means(result.train_losses)
        first, last = (f"{m:.4g}" for m in means) if means else ("-", "-")
        val = validation_summary(result.validation) or "-"
        per_step, rest = step_split(result, phase_seconds[PHASE_OF_STAGE[key]])
        lines.append(f"| {key} | `{STAGE_DIRS[key]}/` | {result.final_step} | {first} | {last} | {per_step:.2f} | "
                     f"{rest:.1f} | {val} |")
    start = (f"from the base `{portable_path(c.base, state.out)}` (stage 1's backbone_dir; its VQ-VAE decodes stage 2's occupancy)"
             if c.base is not None else "from random weights")
    lines += ["", f"A few steps per stage on the tiny model, {start}.", ""]
    if state.targets:
        lines += ["## What the model learnt, against what needs no model", "",
                  render_targets(state.targets, state.references), ""]
    if state.baselines:
        control = [] if state.visual_control is None else [BaselineL2(NO_VISUAL_PLANNER, state.visual_control.result)]
        lines += ["## Planning beside kinematic baselines", "",
                  "L2 at waypoint T (UniAD convention) and the ST-P3 average, on the frames the evaluation scores: "
                  "the model against keeping the current velocity and against standing still"
                  + ("; and the same stage 3 with a head that does not read the pooled visual vector "
                     f"(`{STAGE_DIRS[NO_VISUAL_KEY]}/`), given the model's meta actions." if control else "."), "",
                  render_baselines_table("OccVLA", state.eval_results.planning_l2, control + state.baselines), ""]
    if state.drive is not None:
        gif = None if state.drive.gif is None else portable_path(state.drive.gif, state.out)
        lines += render_drive_section(state.drive, gif)
    # The evaluation's section names its checkpoint and split as report_paths writes them (the report is
    # read elsewhere); its facts are taken first, so the display copy needs no path to crawl lineage from.
    trained = state.trained
    shown = replace(trained, checkpoint=Path(portable_path(trained.checkpoint, state.out)),
                    recorded_facts=trained.facts)
    lines.append(render_eval_report(state.eval_results, shown, Path(portable_path(state.out / PREPARED_DIR / "val",
                                                                                  state.out)),
                                    "Evaluation on the val split", picture_prefix=f"{EVAL_DIR}/",
                                    heading_level_offset=1))
    return "\n".join(lines) + "\n"
