"""`occvla demo --out RUN`: the whole pipeline on the embedded synthetic default, in one process.

    synth -> prepare (train + val) -> VQ-VAE -> stage 1 -> stage 2 -> stage 3 -> stage 3 without visual
    -> eval -> planning without visual -> drive -> report.md

"stage 3 without visual" trains the control of issue 24's "the visual vector does measurable work": the
same stage 3 (budget, seed, stage 3's cached meta actions) with a planning head that does not read the
pooled visual vector; "planning without visual" scores it on the evaluation's frames, paired with the
model (experiments/visual_control.py), and judges the targets.

Each phase is one step of `pipeline.py` and prints one progress line when it starts and one when it
ends. The run directory records the resolved demo config first (`demo_config.json`), each training
stage its own resolved config, and `report.md` last: a run without `report.md` did not finish.

    RUN/demo_config.json   the resolved DemoConfig
    RUN/world/             the synthetic nuScenes / Occ3D / NuScenes-QA source
    RUN/prepared/{train,val}/
    RUN/vqvae/ RUN/stage1/ RUN/stage2/ RUN/stage3/   training runs (checkpoints, logs, config.json)
    RUN/stage3_no_visual/  the control's stage 3 (use_visual=false)
    RUN/eval/              metrics.json, predictions.jsonl, report.md, pictures/
    RUN/drive/             closed-loop routes per policy, the model's first route as a GIF (demo_drive)
    RUN/report.md          phase timings, training summary, the evaluation's tables and pictures
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.eval.results import PREDICTIONS_FILE
from occvla.experiments import pipeline
from occvla.experiments.base_check import vqvae_reconstruction
from occvla.experiments.demo_config import NO_VISUAL_KEY, STAGE_DIRS, DemoConfig
from occvla.experiments.demo_drive import DRIVE_DIR, drive_demo, drive_line
from occvla.experiments.demo_report import (
    DEMO_CONFIG_FILE,
    REPORT_FILE,
    DemoState,
    PhaseRecord,
    render_demo_report,
)
from occvla.experiments.demo_targets import read_predictions, references, render_targets, targets
from occvla.experiments.report_paths import portable_path
from occvla.experiments.visual_control import (
    NO_VISUAL_SWITCH,
    VisualControlError,
    plan_control,
    seed_plan_cache,
)
from occvla.models.stage import Stage
from occvla.output_dir import check_replaceable, output_lock, remove_stale_temps_within, write_marker
from occvla.train.run_stage import train_stage

COMMAND = "demo"  # the name in the output folder's marker and lock (occvla/output_dir.py)
_EVAL_SHOWN = (("L2 avg ST-P3 (m)", "l2_mean_upto_avg_m"), ("L2 avg UniAD (m)", "l2_at_avg_m"),
               ("meta overall (%)", "meta_overall_acc_pct"), ("Occ3D mIoU (%)", "occ_miou_pct"),
               ("QA acc (%)", "qa_acc_pct"))


class PhaseError(RuntimeError):
    """A phase failed; the message names the phase, the cause and where the partial run is."""


# ---- phases ---------------------------------------------------------------------------------------

def phase_synth(state: DemoState) -> str:
    return pipeline.world_counts(pipeline.synth_world(state.out / pipeline.WORLD_DIR, state.config.world))


def phase_prepare(state: DemoState) -> str:
    base = state.config.base
    return pipeline.prepare_world(state.out / pipeline.WORLD_DIR, state.out / pipeline.PREPARED_DIR,
                                  tokenizer_from=None if base is None else Path(base))


def _train_stage(state: DemoState, stage_key: str, data: Path, run_key: str | None = None, **fields) -> str:
    """Train `stage_key`'s stage with its budget into the run folder of `run_key` (default: the stage's)."""
    c = state.config
    config = pipeline.stage_config(c.model_preset, Stage.parse(stage_key), c.budget(stage_key), c.batch,
                                   c.world.seed, **fields)
    run_key = run_key or stage_key
    result = train_stage(config, data, state.out / STAGE_DIRS[run_key], progress=False)
    state.stage_results[run_key] = result
    val = pipeline.validation_summary(result.validation)
    loss_text = pipeline.loss_change(result) or "no steps"
    return f"{result.final_step} steps, {loss_text}" + (f"; validation: {val}" if val else "")


def _run(state: DemoState, stage_key: str) -> Path:
    return state.out / STAGE_DIRS[stage_key]


def _vqvae(state: DemoState) -> Path:
    """The VQ-VAE stage 2 decodes through: the base's, or the one this demo trains."""
    return state.config.base_vqvae or _run(state, "vqvae")


def phase_vqvae(state: DemoState) -> str:
    if state.config.base_vqvae is not None:
        state.vqvae_reconstruction = vqvae_reconstruction(state.config.base_vqvae, state.out / pipeline.PREPARED_DIR)
        frames, scalars = state.vqvae_reconstruction
        return (f"the base's ({portable_path(state.config.base_vqvae, state.out)}), not trained here; its "
                f"reconstruction on this world's {frames} frames: mIoU {scalars['occ_miou_pct']:.1f} %, car IoU {scalars['occ_iou_car_pct']:.1f} %")
    return _train_stage(state, "vqvae", state.out / pipeline.WORLD_DIR / "occ3d")


def phase_stage1(state: DemoState) -> str:
    base = state.config.base
    start = {} if base is None else {"backbone_dir": str(Path(base).resolve())}
    return _train_stage(state, "1", state.out / pipeline.PREPARED_DIR,
                        **pipeline.cot_mixture(state.config.cot_repeats), **start)


def phase_stage2(state: DemoState) -> str:
    return _train_stage(state, "2", state.out / pipeline.PREPARED_DIR,
                        **pipeline.cot_mixture(state.config.cot_repeats),
                        **pipeline.lineage(_run(state, "1"), vqvae_from=_vqvae(state),
                                           occ_stream_from=pipeline.base_stream(state.config.base)))


def phase_stage3(state: DemoState) -> str:
    return _train_stage(state, "3", state.out / pipeline.PREPARED_DIR, **pipeline.lineage(_run(state, "2")))


def phase_stage3_without_visual(state: DemoState) -> str:
    """Stage 3 again from the same stage 2, its head without the visual input; stage 3's meta-action
    cache is reused (the same VLM predicts the same actions) and no validation batch is spent: the
    control is scored by `phase_planning_without_visual`."""
    shared = seed_plan_cache(_run(state, NO_VISUAL_KEY), _run(state, "3"))
    summary = _train_stage(state, "3", state.out / pipeline.PREPARED_DIR, run_key=NO_VISUAL_KEY,
                           **pipeline.lineage(_run(state, "2")), **NO_VISUAL_SWITCH, val_batches=0)
    return summary + ("; meta-action cache from stage3" if shared else "")


def phase_eval(state: DemoState) -> str:
    c = state.config
    val = state.out / pipeline.PREPARED_DIR / "val"
    state.trained = pipeline.load_for_eval(_run(state, "3"), val)
    state.eval_results = pipeline.evaluate_trained(state.trained, val, state.out / pipeline.EVAL_DIR, c.eval,
                                                   title="Evaluation on the val split")
    state.baselines = pipeline.eval_frame_baselines(val, state.trained.model.config, state.trained.tokenizer,
                                                    c.eval.max_frames)
    predictions = read_predictions(state.out / pipeline.EVAL_DIR / PREDICTIONS_FILE)
    state.references = references(state.out / pipeline.PREPARED_DIR, predictions, c.world.seed,
                                  c.world.frames_per_scene, state.baselines, state.vqvae_reconstruction,
                                  c.world.world_version)
    return pipeline.scalar_line(state.eval_results, _EVAL_SHOWN)


def phase_planning_without_visual(state: DemoState) -> str:
    """The control planned on the evaluation's frames with its meta actions, paired with the model's
    plans; then every target is judged."""
    val = state.out / pipeline.PREPARED_DIR / "val"
    predictions = read_predictions(state.out / pipeline.EVAL_DIR / PREDICTIONS_FILE)
    control = pipeline.load_for_eval(_run(state, NO_VISUAL_KEY), val)
    state.visual_control = plan_control(state.trained, control, val, predictions, state.config.eval.max_frames)
    paired, scalars = state.visual_control.paired, state.eval_results.scalars()
    evaluated = scalars.get("l2_mean_upto_avg_m")
    if evaluated is None or abs(paired.with_visual_m - evaluated) > 1e-6:
        raise VisualControlError(f"the paired frames' mean L2 with the visual vector ({paired.with_visual_m:.6f} m) "
                                 f"is not the evaluation's ({evaluated}): the pairing is not over its frames")
    state.targets = targets(scalars, predictions, state.references, paired)
    return paired.describe()


def phase_drive(state: DemoState) -> str:
    c = state.config
    if c.drive.routes == 0:
        return "skipped (0 routes)"
    state.drive = drive_demo(c.drive, _run(state, "3"), state.out / pipeline.PREPARED_DIR / "train",
                             c.world.image_size, state.out / DRIVE_DIR, log=lambda text: None)
    return drive_line(state.drive)


def phase_report(state: DemoState) -> str:
    path = state.out / REPORT_FILE
    write_text_atomic(path, render_demo_report(state))
    return str(path)


PHASES: tuple[tuple[str, Callable[[DemoState], str]], ...] = (
    ("synth", phase_synth),
    ("prepare", phase_prepare),
    ("vqvae", phase_vqvae),
    ("stage 1", phase_stage1),
    ("stage 2", phase_stage2),
    ("stage 3", phase_stage3),
    ("stage 3 without visual", phase_stage3_without_visual),
    ("eval", phase_eval),
    ("planning without visual", phase_planning_without_visual),
    ("drive", phase_drive),
    ("report", phase_report),
)


# ---- driver -------------------------------------------------------------------------------------------

def run_demo(out: Path, config: DemoConfig, overwrite: bool = False, echo: Callable[[str], None] = print) -> DemoState:
    """The whole pipeline into `out`, one writer at a time; `overwrite` replaces only an earlier demo's folder."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out, COMMAND):
        remove_stale_temps_within(out)
        if out.exists() and any(out.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{out}: already exists and is not empty (pass --overwrite to replace it)")
            check_replaceable(out, COMMAND)
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        write_marker(out, COMMAND)
        return _run_phases(out, config, echo)


def _run_phases(out: Path, config: DemoConfig, echo: Callable[[str], None]) -> DemoState:
    pipeline.write_json_atomic(out / DEMO_CONFIG_FILE, asdict(config))
    state = DemoState(out=out, config=config)
    t_all, c_all = time.perf_counter(), time.process_time()
    for number, (name, phase) in enumerate(PHASES, start=1):
        echo(f"[{number}/{len(PHASES)}] {name} ...")
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            summary = phase(state)
        except Exception as exc:
            raise PhaseError(f"phase {name} failed ({type(exc).__name__}: {exc}); the unfinished run is in {out} "
                             f"(no {REPORT_FILE})") from exc
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        state.phases.append(PhaseRecord(name, seconds, cpu, summary))
        echo(f"[{number}/{len(PHASES)}] {name} done in {seconds:.1f} s (CPU {cpu:.1f} s): {summary}")
    echo(f"demo finished in {time.perf_counter() - t_all:.1f} s (CPU {time.process_time() - c_all:.1f} s); "
         f"report: {out / REPORT_FILE}")
    if state.targets:
        echo("\nWhat the model learnt, against what needs no model (val frames of the evaluation):\n"
             + render_targets(state.targets, state.references))
    return state
