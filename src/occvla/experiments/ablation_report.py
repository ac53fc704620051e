"""`ablation.md` and `ablation.json` from a finished ablation folder (see `ablation.py`).

The tables are `occvla.eval.compare`'s (planning in the shape of the paper's Table 5, meta-action
accuracy in the shape of Table 4, QA and occupancy), one row per variant, mean ± sd over seeds; the
numbers are read back from each evaluation's metrics.json. The findings section states each switch's
effect on the metric the paper reports for it, whichever way it falls, beside the spread over seeds
("larger than the spread" = |difference of means| > the larger of the two sample sds: a screen for
which differences are worth more seeds), and the paired comparison the seeds allow: both variants of a
seed share its world, its stage 1 and (for the ego-history switch) its stage 2, so the per-seed
differences on - off are what the switch changed; their mean, sd, how many seeds each way, and a
two-sided paired t-test over seeds. The driving scores (non-reactive PDMS / EPDMS of the val
predictions, the closed-loop driving score: `ablation_scores.py`) get their own table and the same
findings for both switches.
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import asdict, dataclass
from pathlib import Path

from scipy import stats as scipy_stats

from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.eval.compare import ComparedRun, comparison_report
from occvla.eval.results import METRICS_FILE, PREDICTIONS_FILE
from occvla.experiments.ablation_config import VARIANTS, AblationConfig, Variant
from occvla.experiments.ablation_plan import RunSpec, eval_dir, seed_dir
from occvla.experiments.ablation_scores import DRIVING_SCORE, EPDMS, PDMS, ROUTE_COMPLETION, read_scores
from occvla.experiments.demo_targets import distinct_meta_actions, history_copy, read_predictions, references
from occvla.experiments.pipeline import PREPARED_DIR, eval_frame_baselines
from occvla.experiments.report_paths import PATHS_NOTE, TRAIN_PATH_FIELDS, portable_fields, portable_path
from occvla.models.presets import preset
from occvla.train.loop import RESOLVED_CONFIG_FILE

TITLE = "OccVLA ablation: occupancy supervision (Table 4) x ego history (Table 5)"
METHOD = "OccVLA"
CHECK, CROSS = "✓", "✗"


@dataclass(frozen=True)
class Comparison:
    """One finding: `metric` of variant `a` (switch on) against variant `b` (switch off)."""

    switch: str
    context: str
    metric: str
    label: str
    unit: str
    a: Variant
    b: Variant


def _occupancy_switch(metric: str, label: str, unit: str) -> Comparison:
    """Stage 2 with lambda > 0 against lambda = 0, both planning with the ego history (the paper's Table 4)."""
    return Comparison("occupancy", "with ego history", metric, label, unit, Variant(True, True), Variant(False, True))


COMPARISONS = (
    _occupancy_switch("meta_overall_acc_pct", "meta-action both-right", "%"),
    _occupancy_switch("meta_velocity_acc_pct", "meta-action velocity", "%"),
    _occupancy_switch("meta_direction_acc_pct", "meta-action direction", "%"),
    _occupancy_switch("qa_acc_pct", "NuScenes-QA accuracy", "%"),
    # The check that the switch did what it says: without supervision the occupancy head stays untrained.
    _occupancy_switch("occ_miou_pct", "Occ3D mIoU", "%"),
    _occupancy_switch("l2_mean_upto_avg_m", "planning L2 avg (ST-P3)", "m"),
    Comparison("ego history", "with occupancy", "l2_mean_upto_avg_m", "planning L2 avg (ST-P3)", "m",
               Variant(True, True), Variant(True, False)),
    Comparison("ego history", "without occupancy", "l2_mean_upto_avg_m", "planning L2 avg (ST-P3)", "m",
               Variant(False, True), Variant(False, False)),
    Comparison("ego history", "with occupancy", "l2_at_avg_m", "planning L2 avg (UniAD)", "m",
               Variant(True, True), Variant(True, False)),
)


def _both_switches(metric: str, label: str, unit: str) -> tuple[Comparison, ...]:
    """Occupancy (with ego history) and ego history (with and without occupancy) on one metric."""
    return (_occupancy_switch(metric, label, unit),
            Comparison("ego history", "with occupancy", metric, label, unit, Variant(True, True), Variant(True, False)),
            Comparison("ego history", "without occupancy", metric, label, unit, Variant(False, True),
                       Variant(False, False)))


# Scored on every evaluation; the closed loop only with drive_routes > 0 (`comparisons`).
NON_REACTIVE_COMPARISONS = (*_both_switches(PDMS, "PDMS (non-reactive, val predictions)", ""),
                            *_both_switches(EPDMS, "EPDMS (non-reactive, val predictions)", ""))
CLOSED_LOOP_COMPARISONS = _both_switches(DRIVING_SCORE, "driving score (closed loop)", "")
# The driving-score table's columns: (scalar, header, decimals).
DRIVING_COLUMNS = ((PDMS, "PDMS", 3), (EPDMS, "EPDMS", 3), (DRIVING_SCORE, "driving score", 1),
                   (ROUTE_COMPLETION, "route completion %", 1))


def comparisons(config: AblationConfig) -> tuple[Comparison, ...]:
    """Every finding the ablation reports: the closed-loop ones only when it drove routes."""
    return COMPARISONS + NON_REACTIVE_COMPARISONS + (CLOSED_LOOP_COMPARISONS if config.drive_routes else ())


def _mark(flag: bool) -> str:
    return CHECK if flag else CROSS


def _mean_sd(values: list[float]) -> tuple[float, float | None]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else None)


def _scalars(out: Path, seed: int, variant: Variant) -> dict[str, float]:
    """The evaluation's scalars and the driving scores recorded beside it (their keys do not overlap)."""
    folder = eval_dir(out, seed, variant)
    scalars = json.loads((folder / METRICS_FILE).read_text())["scalars"]
    driving = read_scores(folder)
    assert not set(scalars) & set(driving), sorted(set(scalars) & set(driving))
    return {**scalars, **driving}


def paired_differences(c: Comparison, per_variant: dict[str, dict]) -> dict | None:
    """Per seed `on - off` of `c.metric` (seeds where both have it), with the paired t-test over seeds;
    None below two seeds."""
    on, off = per_variant[c.a.key]["scalars"], per_variant[c.b.key]["scalars"]
    diffs = {seed: on[seed][c.metric] - off[seed][c.metric]
             for seed in on if seed in off and c.metric in on[seed] and c.metric in off[seed]}
    if len(diffs) < 2:
        return None
    values = list(diffs.values())
    mean, sd = statistics.fmean(values), statistics.stdev(values)
    if sd > 0:
        t = mean / (sd / math.sqrt(len(values)))
        p = float(2 * scipy_stats.t.sf(abs(t), df=len(values) - 1))
    else:  # every seed moved by the same amount: no spread to test against
        t, p = (math.inf if mean else 0.0), (0.0 if mean else 1.0)
    return {"per_seed": diffs, "mean": mean, "sd": sd, "seeds_higher": sum(v > 0 for v in values),
            "seeds_lower": sum(v < 0 for v in values), "t": t if math.isfinite(t) else None, "p": p}


def _finding(c: Comparison, per_variant: dict[str, dict]) -> dict:
    stats = {}
    for side, variant in (("on", c.a), ("off", c.b)):
        values = [s[c.metric] for s in per_variant[variant.key]["scalars"].values() if c.metric in s]
        stats[side] = _mean_sd(values) if values else None
    if stats["on"] is None or stats["off"] is None:
        return {**asdict(c), "a": c.a.key, "b": c.b.key, "text": f"{c.label}: not measured"}
    (mean_on, sd_on), (mean_off, sd_off) = stats["on"], stats["off"]
    diff = mean_on - mean_off
    spreads = [sd for sd in (sd_on, sd_off) if sd is not None]
    if not spreads:
        verdict = "one seed: no spread to compare against"
    elif abs(diff) > max(spreads):
        verdict = "larger than the spread over seeds"
    else:
        verdict = "within the spread over seeds"

    unit = f" {c.unit}" if c.unit else ""  # PDMS and the driving score are unitless

    def show(mean: float, sd: float | None) -> str:
        return f"{mean:.3f}" + ("" if sd is None else f" ± {sd:.3f}") + unit

    text = (f"{c.switch} ({c.context}): {c.label} {show(mean_on, sd_on)} with vs {show(mean_off, sd_off)} "
            f"without (difference {diff:+.3f}{unit}; {verdict})")
    paired = paired_differences(c, per_variant)
    if paired is not None:
        n = len(paired["per_seed"])
        t = "t undefined (no spread)" if paired["t"] is None else f"t = {paired['t']:+.2f}"
        text += (f"; paired over {n} seeds: {paired['mean']:+.3f} ± {paired['sd']:.3f}{unit}, higher with it "
                 f"in {paired['seeds_higher']} of {n}, lower in {paired['seeds_lower']}, {t}, p = {paired['p']:.3f}")
    return {"switch": c.switch, "context": c.context, "metric": c.metric, "with": variant_stats(mean_on, sd_on),
            "without": variant_stats(mean_off, sd_off), "difference": diff, "verdict": verdict,
            "paired": paired, "text": text}


def variant_stats(mean: float, sd: float | None) -> dict:
    return {"mean": mean, "sd": sd}


def render_ablation(out: Path, config: AblationConfig, runs: list[RunSpec]) -> tuple[dict, str]:
    """-> (ablation.json content, ablation.md text)."""
    out = Path(out)
    compared, per_variant = [], {}
    for variant in VARIANTS:
        dirs = tuple(eval_dir(out, s, variant) for s in config.seeds)
        settings = (("Occupancy", _mark(variant.occupancy)), ("Ego trajectory", _mark(variant.ego_history)))
        compared.append(ComparedRun(METHOD, settings, dirs))
        scalars = {str(s): _scalars(out, s, variant) for s in config.seeds}
        keys = sorted(set.intersection(*(set(v) for v in scalars.values())))
        summary = {k: _mean_sd([scalars[str(s)][k] for s in config.seeds]) for k in keys}
        per_variant[variant.key] = {
            "occupancy": variant.occupancy, "ego_history": variant.ego_history,
            "stage2_run": variant.stage2_run, "stage3_run": variant.stage3_run,
            "eval_dirs": {str(s): portable_path(d, out) for s, d in zip(config.seeds, dirs, strict=True)},
            "scalars": scalars,
            "mean": {k: m for k, (m, _) in summary.items()},
            "sd": {k: sd for k, (_, sd) in summary.items()},
        }
    findings = [_finding(c, per_variant) for c in comparisons(config)]
    baselines = kinematic_baselines(out, config)
    # Each run's resolved config as it trained, its paths written relative (report_paths): the run's own
    # config.json keeps them absolute, for its lineage and for the re-run's reuse check.
    run_configs = [{"seed": r.seed, "name": r.name, "stage": r.stage.value,
                    "config": portable_fields(json.loads((seed_dir(out, r.seed) / r.name / RESOLVED_CONFIG_FILE)
                                                         .read_text()), TRAIN_PATH_FIELDS, out)}
                   for r in runs]
    content = {"paths": PATHS_NOTE, "config": written_config(out, config), "variants": per_variant,
               "findings": findings, "baselines": baselines, "runs": run_configs}

    vqvae = "the base's VQ-VAE (not trained here)" if config.base is not None else f"VQ-VAE {config.vqvae_steps}"
    start = (f"Every seed starts from the base `{portable_path(config.base, out)}` (stage 1 from its backbone, "
             "stage 2 decoding through its VQ-VAE; splits tokenized with its tokenizer)." if config.base is not None
             else "Every seed starts from random weights.")
    budget = (f"{vqvae}, stage 1 {config.stage1_steps}, stage 2 {config.stage2_steps}, "
              f"stage 3 {config.stage3_steps} optimizer steps of global batch {config.global_batch_size} "
              f"(peak learning rates: stages 1 / 2 / 3 {config.stage1_lr:g} / {config.stage2_lr:g} / {config.stage3_lr:g}; "
              "0: the stage config's)")
    lines = [comparison_report(compared, TITLE), "## Setup", "",
             f"One synthetic world ({config.scenes} scenes x {config.frames_per_scene} key frames, "
             f"{config.image_size}-px views, world version {config.world_version}, world seed {config.world_seed}); "
             "training seeds "
             f"{', '.join(map(str, config.seeds))}; model preset `{config.model_preset}`; budget per variant: {budget}. "
             f"Occupancy ✓ is stage 2 with lambda = {config.occ_loss_weight:g}, ✗ with lambda = 0 (the occupancy "
             "loss is computed and logged but carries no weight); Ego trajectory is the planning head's history "
             "input. Per seed, stage 1 (and a VQ-VAE trained here) is shared by the four variants and each stage 2 by the two "
             "variants of its lambda. Evaluated on the val split; rows print mean ± sd over seeds. " + start, "",
             "## Findings", ""]
    lines += [f"- {f['text']}" for f in findings]
    constant = constant_meta_actions(out, config)
    content["constant_meta_actions"] = constant
    if constant:
        lines += ["", "Predicted meta actions that take one value on every val frame (the accuracy is then that "
                  "value's share of the frames, not a sign of reading the scene): "
                  + "; ".join(f"{c['variant']} seed {c['seed']}: {c['action']}" for c in constant) + "."]
    lines += ["", "Kinematic baselines on the same val frames (no model): "
              + "; ".join(f"{b['name']} planning L2 avg (ST-P3) {b['l2_mean_upto_avg_m']:.3f} m, "
                          f"(UniAD) {b['l2_at_avg_m']:.3f} m" for b in baselines) + "."]
    lines += ["", *driving_section(config, per_variant)]
    content["learning"] = learning_indicators(out, config)
    lines += ["", "## What needs no model, and what the variants learnt", ""]
    lines += no_model_lines(out, config, content)
    lines += ["", "| variant | generated History line = prompt's past action | distinct meta actions predicted |",
              "| --- | ---: | ---: |"]
    for key, row in content["learning"].items():
        lines.append(f"| {key} | {_mean_sd_text(row['history_copy_pct'], '%')} | "
                     f"{_mean_sd_text(row['distinct_meta_actions'], '')} |")
    lines += ["", "## Runs", "", "| seed | run | stage | overrides |", "| ---: | --- | --- | --- |"]
    lines += [f"| {r.seed} | `seed_{r.seed}/{r.name}/` | {r.stage.value} | {' '.join(f'`{o}`' for o in r.switches)} |"
              for r in runs]
    return content, "\n".join(lines) + "\n"


def driving_section(config: AblationConfig, per_variant: dict[str, dict]) -> list[str]:
    """The driving scores of every variant, mean ± sd over the seeds that have each."""
    closed_loop = (f"the checkpoint driven closed loop on {config.drive_routes} held-out route(s) of the causal world "
                   f"(world seed {config.drive_world_seed}, {config.drive_route_frames} logged steps each, cut at "
                   f"{config.drive_max_steps} closed-loop steps of 0.5 s; the other agents react): driving score = "
                   "route completion x infraction penalties (Bench2Drive), 0-100"
                   if config.drive_routes else "no closed loop (drive_routes 0)")
    if config.drive_routes and config.world_version != 2:
        closed_loop += f"; the routes are of the causal world (version 2), the variants trained on version {config.world_version}"
    lines = ["## Driving scores", "",
             "PDMS (v1) and EPDMS (v2, human-filtered) of each evaluation's val predictions, non-reactive "
             "(NAVSIM-style on the ablation's own world, EP normalised by the rule-based expert; "
             "occvla.drive.prediction_scores); " + closed_loop + ". Rows: mean ± sd over seeds.", "",
             "| variant | Occupancy | Ego trajectory | " + " | ".join(h for _, h, _ in DRIVING_COLUMNS) + " |",
             "| --- | :---: | :---: |" + " ---: |" * len(DRIVING_COLUMNS)]
    for variant in VARIANTS:
        seeds = per_variant[variant.key]["scalars"].values()
        cells = []
        for key, _, decimals in DRIVING_COLUMNS:
            values = [s[key] for s in seeds if key in s]
            if not values:
                cells.append("-")
                continue
            mean, sd = _mean_sd(values)
            cells.append(f"{mean:.{decimals}f}" + ("" if sd is None else f" ± {sd:.{decimals}f}"))
        lines.append(f"| {variant.key} | {_mark(variant.occupancy)} | {_mark(variant.ego_history)} | "
                     + " | ".join(cells) + " |")
    return lines


def written_config(out: Path, config: AblationConfig) -> dict:
    """The AblationConfig as ablation_config.json and ablation.json write it: `base` by report_paths."""
    return portable_fields(asdict(config), ("base",), out)


def _mean_sd_text(values: list[float], unit: str) -> str:
    if not values:
        return "-"
    mean, sd = _mean_sd(values)
    return f"{mean:.1f}" + ("" if sd is None else f" ± {sd:.1f}") + (f" {unit}" if unit else "")


def learning_indicators(out: Path, config: AblationConfig) -> dict[str, dict]:
    """Per variant, over seeds: how often the generated History line copies the prompt's past action,
    and how many distinct meta actions were predicted (1 = the accuracy is a class share)."""
    found = {}
    for variant in VARIANTS:
        copies, distinct = [], []
        for seed in config.seeds:
            predictions = read_predictions(eval_dir(out, seed, variant) / PREDICTIONS_FILE)
            copy_pct, _ = history_copy(predictions)
            if copy_pct is not None:
                copies.append(copy_pct)
            distinct.append(float(distinct_meta_actions(predictions)))
        found[variant.key] = {"history_copy_pct": copies, "distinct_meta_actions": distinct}
    return found


def no_model_lines(out: Path, config: AblationConfig, content: dict) -> list[str]:
    """The ego-status MLP planner (AD-MLP) and the no-model meta-action classifiers, trained on the train
    split and scored on the frames seed 0's full model was evaluated on (every variant's are the same)."""
    predictions = read_predictions(eval_dir(out, config.seeds[0], VARIANTS[0]) / PREDICTIONS_FILE)
    try:
        refs = references(Path(out) / PREPARED_DIR, predictions, config.world_seed, config.frames_per_scene, (), None,
                          config.world_version)
    except ValueError as exc:  # a micro world without labelled frames in a split
        content["no_model"] = {"error": str(exc)}
        return [f"Not measured: {exc}."]
    content["no_model"] = {"ego_status_mlp_l2_m": refs.ego_status_mlp_l2_m,
                           "classifiers": [asdict(c) for c in refs.classifiers]}
    mlp = "-" if refs.ego_status_mlp_l2_m is None else f"{refs.ego_status_mlp_l2_m:.3f} m"
    lines = [f"- Ego-status MLP planner (AD-MLP, ego history + velocity + acceleration only): planning L2 avg "
             f"(ST-P3) {mlp}."]
    lines += [f"- Meta action from {c.name}: both-right {c.both_right_pct:.1f} %, velocity {c.velocity_acc_pct:.1f} %, "
              f"direction {c.direction_acc_pct:.1f} % ({c.frames} frames)." for c in refs.classifiers]
    return lines


def kinematic_baselines(out: Path, config: AblationConfig) -> list[dict]:
    """Constant velocity and standing still, scored like the variants on the frames they were evaluated on."""
    prepared = Path(out) / PREPARED_DIR
    tokenizer = load_tokenizer(prepared / "train" / TOKENIZER_DIRNAME)
    return [{"name": b.name, "num_frames": b.result.num_frames,
             "l2_mean_upto_avg_m": b.result.l2_mean_upto_horizon_m.avg, "l2_at_avg_m": b.result.l2_at_horizon_m.avg}
            for b in eval_frame_baselines(prepared / "val", preset(config.model_preset), tokenizer,
                                          config.eval_max_frames)]


def constant_meta_actions(out: Path, config: AblationConfig) -> list[dict]:
    """The (variant, seed) evaluations whose generated meta action is the same on every frame."""
    found = []
    for variant in VARIANTS:
        for seed in config.seeds:
            rows = read_predictions(eval_dir(out, seed, variant) / PREDICTIONS_FILE)
            actions = {(r["meta_action"]["velocity"], r["meta_action"]["direction"]) for r in rows}
            if len(rows) > 1 and len(actions) == 1:
                found.append({"variant": variant.key, "seed": seed, "action": ", ".join(actions.pop())})
    return found
