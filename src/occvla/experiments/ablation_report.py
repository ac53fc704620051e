"""`ablation.md` and `ablation.json` from a finished ablation folder (see `ablation.py`).

The tables are `occvla.eval.compare`'s (planning in the shape of the paper's Table 5, meta-action
accuracy in the shape of Table 4, QA and occupancy), one row per variant, mean ± sd over seeds; the
numbers are read back from each evaluation's metrics.json. The findings section states each switch's
effect on the metric the paper reports for it, whichever way it falls, beside the spread over seeds
("larger than the spread" = |difference of means| > the larger of the two sample sds: a screen for
which differences are worth more seeds, not a significance test).
"""

from __future__ import annotations

import json
import statistics
from dataclasses import asdict, dataclass
from pathlib import Path

from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.eval.compare import ComparedRun, comparison_report
from occvla.eval.results import METRICS_FILE, PREDICTIONS_FILE
from occvla.experiments.ablation_config import VARIANTS, AblationConfig, Variant
from occvla.experiments.ablation_plan import RunSpec, eval_dir, seed_dir
from occvla.experiments.pipeline import PREPARED_DIR, eval_frame_baselines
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


def _mark(flag: bool) -> str:
    return CHECK if flag else CROSS


def _mean_sd(values: list[float]) -> tuple[float, float | None]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else None)


def _scalars(out: Path, seed: int, variant: Variant) -> dict[str, float]:
    return json.loads((eval_dir(out, seed, variant) / METRICS_FILE).read_text())["scalars"]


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

    def show(mean: float, sd: float | None) -> str:
        return f"{mean:.3f}" + ("" if sd is None else f" ± {sd:.3f}") + f" {c.unit}"

    text = (f"{c.switch} ({c.context}): {c.label} {show(mean_on, sd_on)} with vs {show(mean_off, sd_off)} "
            f"without (difference {diff:+.3f} {c.unit}; {verdict})")
    return {"switch": c.switch, "context": c.context, "metric": c.metric, "with": variant_stats(mean_on, sd_on),
            "without": variant_stats(mean_off, sd_off), "difference": diff, "verdict": verdict, "text": text}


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
            "eval_dirs": {str(s): str(d) for s, d in zip(config.seeds, dirs, strict=True)},
            "scalars": scalars,
            "mean": {k: m for k, (m, _) in summary.items()},
            "sd": {k: sd for k, (_, sd) in summary.items()},
        }
    findings = [_finding(c, per_variant) for c in COMPARISONS]
    baselines = kinematic_baselines(out, config)
    run_configs = [{"seed": r.seed, "name": r.name, "stage": r.stage.value,
                    "config": json.loads((seed_dir(out, r.seed) / r.name / RESOLVED_CONFIG_FILE).read_text())}
                   for r in runs]
    content = {"config": asdict(config), "variants": per_variant, "findings": findings, "baselines": baselines,
               "runs": run_configs}

    budget = (f"VQ-VAE {config.vqvae_steps}, stage 1 {config.stage1_steps}, stage 2 {config.stage2_steps}, "
              f"stage 3 {config.stage3_steps} optimizer steps of global batch {config.global_batch_size}")
    lines = [comparison_report(compared, TITLE), "## Setup", "",
             f"One synthetic world ({config.scenes} scenes x {config.frames_per_scene} key frames, "
             f"{config.image_size}-px views, world seed {config.world_seed}); training seeds "
             f"{', '.join(map(str, config.seeds))}; model preset `{config.model_preset}`; budget per variant: {budget}. "
             f"Occupancy ✓ is stage 2 with lambda = {config.occ_loss_weight:g}, ✗ with lambda = 0 (the occupancy "
             "loss is computed and logged but carries no weight); Ego trajectory is the planning head's history "
             "input. Per seed, the VQ-VAE and stage 1 are shared by the four variants and each stage 2 by the two "
             "variants of its lambda. Evaluated on the val split; rows print mean ± sd over seeds.", "",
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
    lines += ["", "## Runs", "", "| seed | run | stage | overrides |", "| ---: | --- | --- | --- |"]
    lines += [f"| {r.seed} | `seed_{r.seed}/{r.name}/` | {r.stage.value} | {' '.join(f'`{o}`' for o in r.switches)} |"
              for r in runs]
    return content, "\n".join(lines) + "\n"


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
            rows = [json.loads(line) for line in
                    (eval_dir(out, seed, variant) / PREDICTIONS_FILE).read_text().splitlines() if line]
            actions = {(r["meta_action"]["velocity"], r["meta_action"]["direction"]) for r in rows}
            if len(rows) > 1 and len(actions) == 1:
                found.append({"variant": variant.key, "seed": seed, "action": ", ".join(actions.pop())})
    return found
