"""The paper's ablation as an experiment: occupancy supervision (lambda > 0 vs lambda = 0, Table 4)
crossed with the planning head's ego history (on vs off, Table 5), on one synthetic world, the same
seeds and the same optimizer-step budget for every variant.

Per seed the stages that do not depend on a switch are trained once and shared:

    stage 1 (and vqvae without a base)  shared by all four variants
    stage2_occ / stage2_no_occ          lambda = occ_loss_weight / lambda = 0, both from stage 1
    stage3_{occ,no_occ}_{hist,no_hist}  use_ego_history on / off, from the matching stage 2

By default every seed starts from the shipped base (base/tiny-synthetic), as the paper starts from
PaliGemma2 and OccWorld's VQ-VAE: stage 1 from its backbone, stage 2 decoding through its VQ-VAE
(no VQ-VAE is trained here); `--no-base` trains everything from random weights.

Then each stage-3 checkpoint is evaluated on the val split, its val predictions scored non-reactive
PDMS / EPDMS on the ablation's world and, with drive_routes > 0, the checkpoint driven closed loop on
held-out routes of the causal world (`ablation_scores.py`); `ablation.md` puts the four variants side
by side with `occvla.eval.compare` (mean ± sd over seeds) and a table of the driving scores,
`ablation.json` holding the same numbers and every run's resolved config.

    OUT/ablation_config.json     the resolved AblationConfig (written first; the base's path relative to the
                                 checkout where inside it, as in the reports: occvla.experiments.report_paths)
    OUT/world/ OUT/prepared/     the synthetic source and its train / val splits
    OUT/seed_S/<run>/            training runs (checkpoints, logs, config.json)
    OUT/seed_S/eval/<variant>/   `occvla eval` outputs, and its driving scores (pdm_score/, drive/,
                                 driving_scores.json: see ablation_scores.py)
    OUT/ablation.json, OUT/ablation.md   written last, atomically: without them the run is unfinished

Re-running with the same config reuses every finished run, evaluation and its driving scores (a run
is finished when its newest checkpoint is at max_steps and holds the same resolved config; scores when
they record the evaluation's checkpoint and the drive settings) and resumes an interrupted one. A
folder whose ablation_config.json predates a field reads as `ablation_config.WRITTEN_BEFORE` says
(world_version 1), and is rewritten with every field.

Sizing. The runner measures what each part costs (its progress lines; `timings` in ablation.json:
wall seconds per optimizer step of every run; results/ablation_small/ holds the default run's, and
README's "Measured numbers" quotes them). Both stage-2 variants cost the same (the occupancy loss is
computed at lambda 0 too); each stage-3 lineage first generates a CoT for every train frame (the cache
of predicted meta actions), and each variant is evaluated once. With t_vq, t_1, t_2, t_3 the seconds
per step of each stage, t_cot per cached train frame, t_eval per evaluation and t_score for its
driving scores (PDMS of the val predictions, and drive_routes x at most drive_max_steps closed-loop
steps of the model: ~1-2 s each on the 2-core CPU), a seed costs about

    K_vq t_vq + K_1 t_1 + 2 K_2 t_2 + 4 K_3 t_3 + 2 t_cot x train frames + 4 (t_eval + t_score)

The defaults are the `small` experiment: 24 scenes x 16 frames (304 train / 80 val frames), from the
base, 150 / 50 / 100 steps of stages 1-3, seeds 0-4.

    occvla ablation --out runs/ablation_small

Its report is kept in the repository under results/ablation_small/ (README: what it shows).
CI runs the same code on a micro world (tests/experiments/test_ablation.py: 2 seeds, 1 step per run).
"""

from __future__ import annotations

import functools
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.eval.results import METRICS_FILE
from occvla.experiments import pipeline
from occvla.experiments.ablation_config import VARIANTS, AblationConfig, Variant, read_written_config
from occvla.experiments.ablation_plan import RunSpec, eval_dir, plan_runs, seed_dir
from occvla.experiments.ablation_report import render_ablation, written_config
from occvla.experiments.ablation_scores import score_evaluation
from occvla.experiments.pipeline_config import EvalSettings, WorldConfig
from occvla.models.checkpoint import CHECKPOINTS_DIR, list_checkpoints, load_trainer_state
from occvla.output_dir import check_replaceable, output_lock, remove_stale_temps_within, write_marker
from occvla.train.config import config_to_dict
from occvla.train.loop import RESOLVED_CONFIG_FILE
from occvla.train.plan_cache import PLAN_CACHE_FILE
from occvla.train.run_stage import train_stage

COMMAND = "ablation"  # the name in the output folder's marker and lock (occvla/output_dir.py)
CONFIG_FILE = "ablation_config.json"
REPORT_FILE = "ablation.md"
JSON_FILE = "ablation.json"
_EVAL_SHOWN = (("L2 avg ST-P3", "l2_mean_upto_avg_m"), ("meta overall %", "meta_overall_acc_pct"),
               ("mIoU %", "occ_miou_pct"))


def _finished(run_dir: Path, resolved: dict) -> bool:
    """The run's newest checkpoint is at max_steps and was written with exactly this config."""
    checkpoints = list_checkpoints(run_dir / CHECKPOINTS_DIR)
    if not checkpoints or checkpoints[-1][0] != resolved["max_steps"]:
        return False
    return load_trainer_state(checkpoints[-1][1]).config == resolved


def _seed_plan_cache(run_dir: Path, sibling_dir: Path) -> bool:
    source, target = sibling_dir / PLAN_CACHE_FILE, run_dir / PLAN_CACHE_FILE
    if not source.is_file() or target.is_file():
        return False
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, source.read_text())
    return True


def train_run(out: Path, spec: RunSpec, timings: list[dict],
              previous: dict[tuple[int, str], dict] | None = None) -> str:
    """Train one planned run (or reuse it when finished); -> a one-line summary. A run trained now
    appends its mean wall seconds per optimizer step (data + forward + backward + update) to `timings`;
    a reused one appends the timing an earlier invocation recorded for it (`previous`), if any."""
    run_dir = seed_dir(out, spec.seed) / spec.name
    resolved = config_to_dict(spec.config)
    if _finished(run_dir, resolved):
        if previous and (spec.seed, spec.name) in previous:
            timings.append(previous[(spec.seed, spec.name)])
        return "reused (finished with the same config)"
    saved = run_dir / RESOLVED_CONFIG_FILE
    if saved.is_file() and json.loads(saved.read_text()) != resolved:
        raise ValueError(f"{run_dir}: holds a run with another config (pass overwrite to start the ablation afresh)")
    shared = spec.plan_cache_from is not None and _seed_plan_cache(run_dir, seed_dir(out, spec.seed) / spec.plan_cache_from)
    t0 = time.perf_counter()
    result = train_stage(spec.config, spec.data, run_dir, resume="latest", progress=False)
    per_step = pipeline.seconds_per_step(result)
    timings.append({"seed": spec.seed, "run": spec.name, "stage": spec.stage.value, "steps": len(result.times.forward),
                    "seconds_per_step": per_step, "seconds": time.perf_counter() - t0})
    text = f"{result.final_step} steps ({per_step:.2f} s / step)"
    if result.train_losses:
        text += f", {pipeline.loss_change(result)}"
    return text + (f"; meta-action cache from {spec.plan_cache_from}" if shared else "")


def _same_path(recorded, checkpoint: Path) -> bool:
    """An evaluation's recorded checkpoint is this one, however either was spelled (relative or absolute:
    `--out runs/x` and `--out /abs/runs/x` name the same runs)."""
    return isinstance(recorded, str) and Path(recorded).resolve() == Path(checkpoint).resolve()


def evaluate_variant(out: Path, config: AblationConfig, seed: int, variant: Variant) -> str:
    val = Path(out) / pipeline.PREPARED_DIR / "val"
    target = eval_dir(out, seed, variant)
    trained = pipeline.load_for_eval(seed_dir(out, seed) / variant.stage3_run, val)
    metrics = target / METRICS_FILE
    if metrics.is_file() and _same_path(json.loads(metrics.read_text()).get("checkpoint"), trained.checkpoint):
        return "reused (evaluated this checkpoint)"
    settings = EvalSettings(max_frames=config.eval_max_frames, max_questions=config.eval_max_questions, pictures=0)
    results = pipeline.evaluate_trained(trained, val, target, settings,
                                        title=f"Ablation variant {variant.key}, seed {seed}", overwrite=True)
    return pipeline.scalar_line(results, _EVAL_SHOWN)


def _previous_timings(report_json: Path) -> dict[tuple[int, str], dict]:
    """The per-run timings of an earlier finished invocation (its ablation.json), by (seed, run)."""
    if not report_json.is_file():
        return {}
    try:
        return {(t["seed"], t["run"]): t for t in json.loads(report_json.read_text()).get("timings", [])}
    except (ValueError, KeyError, TypeError):
        return {}  # an unreadable old report only loses its timings


def _prepare_world(out: Path, config: AblationConfig) -> str:
    world = WorldConfig(scenes=config.scenes, frames_per_scene=config.frames_per_scene,
                        image_size=config.image_size, seed=config.world_seed, workers=config.workers,
                        world_version=config.world_version)
    pipeline.synth_world(out / pipeline.WORLD_DIR, world)
    return pipeline.prepare_world(out / pipeline.WORLD_DIR, out / pipeline.PREPARED_DIR,
                                  tokenizer_from=None if config.base is None else Path(config.base))


def _same_config(written: Path, wanted: str) -> bool:
    """The folder's ablation_config.json, read with the fields it predates filled in, is `wanted`."""
    try:
        return read_written_config(written) == json.loads(wanted)
    except ValueError:  # unreadable, or of another AblationConfig: not this ablation
        return False


def run_ablation(out: Path, config: AblationConfig, overwrite: bool = False,
                 echo: Callable[[str], None] = print) -> dict:
    """The whole experiment, one writer at a time; -> the content of ablation.json. `overwrite` replaces
    only an earlier ablation's folder."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out, COMMAND):
        remove_stale_temps_within(out)
        config_path = out / CONFIG_FILE
        wanted = json.dumps(written_config(out, config), indent=1)
        if out.exists() and any(out.iterdir()):
            same = config_path.is_file() and _same_config(config_path, wanted)
            if overwrite:
                check_replaceable(out, COMMAND)
                shutil.rmtree(out)
            elif not same:
                raise FileExistsError(f"{out}: not empty and not an ablation with this config "
                                      f"(pass --overwrite to replace it)")
        out.mkdir(parents=True, exist_ok=True)
        write_marker(out, COMMAND)
        write_text_atomic(config_path, wanted)
        return _run_steps(out, config, echo)


def _run_steps(out: Path, config: AblationConfig, echo: Callable[[str], None]) -> dict:
    previous = _previous_timings(out / JSON_FILE)
    for stale in (out / JSON_FILE, out / REPORT_FILE):
        stale.unlink(missing_ok=True)  # a re-run's report is written anew at the end

    runs = plan_runs(out, config)
    steps: list[tuple[str, Callable[[], str]]] = [("world: synth + prepare", lambda: _prepare_world(out, config))]
    timings: list[dict] = []
    steps += [(f"seed {r.seed}: {r.label} -> seed_{r.seed}/{r.name}",
               functools.partial(train_run, out, r, timings, previous)) for r in runs]
    for s in config.seeds:
        for v in VARIANTS:
            steps.append((f"seed {s}: eval {v.key}", functools.partial(evaluate_variant, out, config, s, v)))
            closed_loop = f" + closed loop ({config.drive_routes} routes)" if config.drive_routes else ""
            steps.append((f"seed {s}: {v.key} PDMS / EPDMS{closed_loop}",
                          functools.partial(score_evaluation, out, config, eval_dir(out, s, v))))
    t_all = time.perf_counter()
    for number, (label, step) in enumerate(steps, start=1):
        echo(f"[{number}/{len(steps)}] {label} ...")
        t0 = time.perf_counter()
        summary = step()
        echo(f"[{number}/{len(steps)}] {label} done in {time.perf_counter() - t0:.1f} s: {summary}")
    content, markdown = render_ablation(out, config, runs)
    content["timings"] = timings  # per run: when it was trained (by this or an earlier invocation)
    write_text_atomic(out / JSON_FILE, json.dumps(content, indent=1, allow_nan=False))
    write_text_atomic(out / REPORT_FILE, markdown)
    echo(f"ablation finished in {time.perf_counter() - t_all:.1f} s; report: {out / REPORT_FILE}")
    return content
