"""The CI-sized ablation: a micro synthetic world, two seeds, one optimizer step per run, the four
variants trained through the shared prefix, evaluated, scored (PDMS / EPDMS, 1 closed-loop route of
2 steps), and reported side by side."""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import pytest

from occvla.cli import main as occvla_main
from occvla.eval.results import PREDICTIONS_FILE
from occvla.eval.trained_model import load_trained_model
from occvla.experiments.ablation_config import VARIANTS, AblationConfig, Variant, read_written_config
from occvla.experiments.ablation_plan import eval_dir, seed_dir
from occvla.experiments.ablation_report import (
    CLOSED_LOOP_COMPARISONS,
    COMPARISONS,
    NON_REACTIVE_COMPARISONS,
    _finding,
    comparisons,
    constant_meta_actions,
    paired_differences,
    written_config,
)
from occvla.experiments.ablation_scores import DRIVE_DIR, SCORES_FILE
from occvla.train.metrics_log import read_metrics

SEEDS = (0, 1)
MICRO = ["--scenes", "2", "--frames-per-scene", "12", "--seeds", *map(str, SEEDS), "--vqvae-steps", "1",
         "--stage1-steps", "1", "--stage2-steps", "1", "--stage3-steps", "1", "--global-batch-size", "1",
         "--micro-batch-size", "1", "--eval-max-questions", "2", "--eval-max-frames", "4",
         "--drive-routes", "1", "--drive-route-frames", "8", "--drive-max-steps", "2"]
CHECKOUT = Path(__file__).resolve().parents[2]
SHARED_RUNS = ("stage1",)  # from the shipped base: no VQ-VAE trained here


def _run(out: Path) -> str:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert occvla_main(["ablation", "--out", str(out), *MICRO]) == 0
    return printed.getvalue()


@pytest.fixture(scope="module")
def ablation_run(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("ablation") / "run"
    return out, _run(out)


def _config(out: Path, seed: int, run: str) -> dict:
    return json.loads((seed_dir(out, seed) / run / "config.json").read_text())


@pytest.mark.slow
def test_report_holds_table4_and_table5_with_mean_and_sd_for_every_variant(ablation_run):
    out, printed = ablation_run
    report = (out / "ablation.md").read_text()
    planning = report.split("## Planning (Tables 1 / 5)")[1].split("## ")[0]
    meta = report.split("## Meta-action accuracy (Table 4)")[1].split("## ")[0]
    for table in (planning, meta):
        for occupancy in ("✓", "✗"):
            for history in ("✓", "✗"):
                row = re.search(rf"^\| OccVLA \| {occupancy} \| {history} \|(.*)$", table, re.M)
                assert row, (occupancy, history, table)
                assert "±" in row.group(1)  # two seeds: mean ± sd
    assert "## Findings" in report and "ego history (with occupancy): planning L2 avg" in report
    assert "occupancy (with ego history): Occ3D mIoU" in report
    content = json.loads((out / "ablation.json").read_text())
    baselines = {b["name"]: b for b in content["baselines"]}
    assert set(baselines) == {"constant velocity", "stand still"}
    assert "constant velocity planning L2 avg (ST-P3)" in report
    # Scored on the same frames as the variants.
    assert baselines["constant velocity"]["num_frames"] == json.loads(
        (seed_dir(out, SEEDS[0]) / "eval" / VARIANTS[0].key / "metrics.json").read_text()
    )["results"]["planning_l2"]["num_frames"]
    assert set(content["variants"]) == {v.key for v in VARIANTS}
    for variant in content["variants"].values():
        assert set(variant["scalars"]) == {str(s) for s in SEEDS}
        assert "l2_mean_upto_avg_m" in variant["mean"] and variant["sd"]["l2_mean_upto_avg_m"] is not None
    assert f"report: {out / 'ablation.md'}" in printed
    # Each finding carries the paired comparison over the seeds, and the report the no-model references
    # and the learning indicators of every variant.
    assert all(f["paired"] is not None and set(f["paired"]["per_seed"]) == {str(s) for s in SEEDS}
               for f in content["findings"] if "paired" in f)
    assert "paired over 2 seeds" in report and "## What needs no model, and what the variants learnt" in report
    assert set(content["learning"]) == {v.key for v in VARIANTS}
    for v in VARIANTS:
        assert re.search(rf"^\| {v.key} \| ", report, re.M), v.key
    assert len(content["timings"]) == 2 * 7 and all(t["seconds_per_step"] > 0 for t in content["timings"])


@pytest.mark.slow
def test_every_variant_gets_pdms_epdms_and_a_driving_score_with_paired_findings(ablation_run):
    out, _ = ablation_run
    report = (out / "ablation.md").read_text()
    content = json.loads((out / "ablation.json").read_text())
    table = report.split("## Driving scores")[1].split("## ")[0]
    for v in VARIANTS:
        row = re.search(rf"^\| {v.key} \| [✓✗] \| [✓✗] \|(.*)$", table, re.M)
        assert row, (v.key, table)
        cells = [c.strip() for c in row.group(1).split("|")[:-1]]
        assert len(cells) == 4 and all("±" in c for c in cells), cells  # two seeds each: mean ± sd
        for seed in SEEDS:
            scores = json.loads((eval_dir(out, seed, v) / SCORES_FILE).read_text())["scalars"]
            assert scores["pdm_frames"] > 0 and 0 <= scores["pdms"] <= 1 and 0 <= scores["epdms"] <= 1
            assert 0 <= scores["driving_score"] <= 100 and 0 <= scores["route_completion_pct"] <= 100
            assert content["variants"][v.key]["scalars"][str(seed)]["pdms"] == scores["pdms"]
            assert (eval_dir(out, seed, v) / DRIVE_DIR / "summary.json").is_file()
    # The four variants drove the same route: one route file each, of the same route.
    routes = {p.name for v in VARIANTS for p in (eval_dir(out, 0, v) / DRIVE_DIR / "routes").iterdir()}
    assert len(routes) == 1
    measured = {f["metric"]: f for f in content["findings"]}
    for metric in ("pdms", "epdms", "driving_score"):
        assert metric in measured and measured[metric]["paired"] is not None, metric
        assert set(measured[metric]["paired"]["per_seed"]) == {str(s) for s in SEEDS}
    assert "occupancy (with ego history): driving score (closed loop)" in report
    assert "ego history (without occupancy): PDMS (non-reactive, val predictions)" in report


@pytest.mark.slow
def test_variants_differ_in_their_configs_and_share_the_common_prefix(ablation_run):
    out, printed = ablation_run
    for seed in SEEDS:
        runs = sorted(p.name for p in seed_dir(out, seed).iterdir() if p.name != "eval")
        assert runs == sorted([*SHARED_RUNS, "stage2_occ", "stage2_no_occ", *(v.stage3_run for v in VARIANTS)])
        stage1 = str((seed_dir(out, seed) / "stage1").resolve())
        assert _config(out, seed, "stage2_occ")["init_from"] == _config(out, seed, "stage2_no_occ")["init_from"] == stage1
        assert (_config(out, seed, "stage2_occ")["occ_loss_weight"], _config(out, seed, "stage2_no_occ")["occ_loss_weight"]) == (1.0, 0.0)
        # lambda 0: the occupancy term is computed and logged, and the total is the text loss alone.
        for record in read_metrics(seed_dir(out, seed) / "stage2_no_occ", "train"):
            assert record["occ"] > 0 and record["loss"] == record["text"]
        for v in VARIANTS:
            c = _config(out, seed, v.stage3_run)
            assert c["use_ego_history"] is v.ego_history and c["seed"] == seed
            assert c["init_from"] == str((seed_dir(out, seed) / v.stage2_run).resolve())
        # The no-history stage 3 starts from its sibling's meta-action cache (same stage 2, same VLM).
        assert re.search(rf"seed_{seed}/stage3_occ_no_hist done .*meta-action cache from stage3_occ_hist", printed)
        # Each shared stage trained once per seed: one line each, not one per variant.
        assert printed.count(f"seed {seed}: stage 1 (shared) -> seed_{seed}/stage1 done") == 1
    trained = load_trained_model(seed_dir(out, 0) / VARIANTS[3].stage3_run, split_dir=out / "prepared" / "val")
    assert trained.config.planning.use_ego_history is False
    report = (out / "ablation.md").read_text()
    # The variants' evaluations are their own: the per-seed eval folders point at four checkpoints.
    checkpoints = {json.loads((seed_dir(out, 0) / "eval" / v.key / "metrics.json").read_text())["checkpoint"] for v in VARIANTS}
    assert len(checkpoints) == 4 and "## Runs" in report


@pytest.mark.slow
def test_the_reports_name_no_path_of_the_machine_they_were_made_on(ablation_run):
    """ablation.md / .json / _config.json: paths relative to the ablation folder (runs, evaluations) or
    to the checkout (the base), so a report read elsewhere says nothing of this tmp dir or checkout."""
    out, _ = ablation_run
    for name in ("ablation.md", "ablation.json", "ablation_config.json"):
        text = (out / name).read_text()
        for machine in (str(out.resolve().parent), str(CHECKOUT)):  # the tmp dir, the checkout
            assert machine not in text, (name, machine)
    content = json.loads((out / "ablation.json").read_text())
    assert content["config"]["base"] == "base/tiny-synthetic"
    assert content["variants"]["occ_hist"]["eval_dirs"]["0"] == "seed_0/eval/occ_hist"
    stage2 = next(r["config"] for r in content["runs"] if (r["seed"], r["name"]) == (0, "stage2_occ"))
    assert (stage2["init_from"], stage2["vqvae_from"]) == ("seed_0/stage1", "base/tiny-synthetic/vqvae")
    assert "the base `base/tiny-synthetic`" in (out / "ablation.md").read_text()


@pytest.mark.slow
def test_rerun_reuses_every_run_and_a_different_config_is_refused(ablation_run, monkeypatch):
    out, _ = ablation_run
    first = json.loads((out / "ablation.json").read_text())["timings"]
    # Named relative this time (the first run had it absolute): the same runs and evaluations, reused.
    monkeypatch.chdir(out.parent)
    scores = {(s, v.key): (eval_dir(out, s, v) / SCORES_FILE).stat().st_mtime_ns for s in SEEDS for v in VARIANTS}
    printed = _run(Path(out.name))
    done = [line for line in printed.splitlines() if " done in " in line]
    assert done and all("reused" in line for line in done[1:]), done
    assert sum("eval" in line for line in done) == len(SEEDS) * len(VARIANTS)
    assert sum("PDMS / EPDMS + closed loop (1 routes)" in line for line in done) == len(SEEDS) * len(VARIANTS)
    # The driving scores too: not one rewritten.
    assert scores == {(s, v.key): (eval_dir(out, s, v) / SCORES_FILE).stat().st_mtime_ns
                      for s in SEEDS for v in VARIANTS}
    assert (out / "ablation.md").is_file()
    # The reused runs keep the timings measured when they were trained.
    content = json.loads((out / "ablation.json").read_text())
    assert len(first) == 2 * 7 and content["timings"] == first
    # A variant whose generated meta action is one value on every frame is named in the report: after one
    # step from the base, some are (which ones depends on the seed; the rule itself is pinned on hand-made
    # predictions below), and exactly those are named.
    constant = []
    for variant in VARIANTS:
        for seed in SEEDS:
            rows = [json.loads(line) for line in (eval_dir(out, seed, variant) / PREDICTIONS_FILE).read_text().splitlines()]
            if len({(r["meta_action"]["velocity"], r["meta_action"]["direction"]) for r in rows}) == 1:
                constant.append((variant.key, seed))
    assert constant and [(e["variant"], e["seed"]) for e in content["constant_meta_actions"]] == constant
    for entry in content["constant_meta_actions"]:
        assert f"{entry['variant']} seed {entry['seed']}: {entry['action']}" in (out / "ablation.md").read_text()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert occvla_main(["ablation", "--out", str(out), *MICRO, "--stage3-steps", "2"]) == 2
    assert "not an ablation with this config" in err.getvalue()


def _write_predictions(out: Path, seed: int, variant, actions: list[tuple[str, str]]) -> None:
    folder = eval_dir(out, seed, variant)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / PREDICTIONS_FILE).write_text("".join(
        json.dumps({"sample_token": f"t{i}", "meta_action": {"velocity": v, "direction": d}}) + "\n"
        for i, (v, d) in enumerate(actions)))


def test_the_constant_meta_action_warning_names_exactly_the_evaluations_that_never_vary(tmp_path):
    config = AblationConfig(seeds=SEEDS)
    # Each factor varies somewhere, but the pair must: one velocity with changing directions varies.
    varied = [("maintain speed", "go straight"), ("maintain speed", "turn left"), ("maintain speed", "go straight")]
    constant = [("decelerate", "stop")] * 3
    for variant in VARIANTS:
        for seed in SEEDS:
            _write_predictions(tmp_path, seed, variant, varied)
    assert constant_meta_actions(tmp_path, config) == []
    _write_predictions(tmp_path, SEEDS[1], VARIANTS[2], constant)
    assert constant_meta_actions(tmp_path, config) == [
        {"variant": VARIANTS[2].key, "seed": SEEDS[1], "action": "decelerate, stop"}]


def test_the_paired_comparison_is_the_per_seed_difference_and_its_t_test():
    # Hand case: on - off per seed is +1, +2, +3 -> mean 2, sd 1, t = 2 / (1 / sqrt 3) = 3.464 with 2
    # degrees of freedom; two-sided p = 1 - t / sqrt(2 + t^2) = 0.0742 (Student's t with 2 df in closed form).
    c = COMPARISONS[0]
    on = {"0": {c.metric: 11.0}, "1": {c.metric: 12.0}, "2": {c.metric: 13.0}}
    off = {"0": {c.metric: 10.0}, "1": {c.metric: 10.0}, "2": {c.metric: 10.0}}
    paired = paired_differences(c, {c.a.key: {"scalars": on}, c.b.key: {"scalars": off}})
    assert paired["per_seed"] == {"0": 1.0, "1": 2.0, "2": 3.0}
    assert (paired["mean"], paired["sd"], paired["seeds_higher"], paired["seeds_lower"]) == (2.0, 1.0, 3, 0)
    assert paired["t"] == pytest.approx(3.4641, abs=1e-4) and paired["p"] == pytest.approx(0.0742, abs=1e-4)
    # One seed: no paired comparison; the same shift on every seed: no spread, t undefined.
    assert paired_differences(c, {c.a.key: {"scalars": {"0": on["0"]}}, c.b.key: {"scalars": {"0": off["0"]}}}) is None
    same = paired_differences(c, {c.a.key: {"scalars": on}, c.b.key: {"scalars": {k: {c.metric: v[c.metric] - 1}
                                                                                   for k, v in on.items()}}})
    assert (same["sd"], same["t"], same["p"]) == (0.0, None, 0.0)


def test_the_driving_scores_are_compared_pairwise_like_the_other_metrics():
    # Hand case: PDMS on - off per seed +0.1, +0.2, +0.3 and the driving score -10, -20, -30 (an effect
    # may fall either way): mean +0.2 / -20, sd 0.1 / 10, t = +-3.464.
    pdms = next(c for c in NON_REACTIVE_COMPARISONS if c.metric == "pdms" and c.switch == "ego history"
                and c.context == "without occupancy")
    ds = next(c for c in CLOSED_LOOP_COMPARISONS if c.switch == "occupancy")
    assert (pdms.a, pdms.b) == (Variant(False, True), Variant(False, False))
    assert (ds.a, ds.b) == (Variant(True, True), Variant(False, True))
    per_variant = {v.key: {"scalars": {str(s): {"pdms": 0.5, "driving_score": 50.0} for s in range(3)}}
                   for v in VARIANTS}
    for s in range(3):
        per_variant[pdms.a.key]["scalars"][str(s)]["pdms"] = 0.5 + 0.1 * (s + 1)
        per_variant[ds.a.key]["scalars"][str(s)]["driving_score"] = 50.0 - 10.0 * (s + 1)
    on_pdms, on_ds = paired_differences(pdms, per_variant), paired_differences(ds, per_variant)
    assert on_pdms["mean"] == pytest.approx(0.2) and on_pdms["sd"] == pytest.approx(0.1)
    assert on_pdms["seeds_higher"] == 3 and on_pdms["t"] == pytest.approx(3.4641, abs=1e-3)
    assert on_ds["mean"] == pytest.approx(-20.0) and on_ds["seeds_lower"] == 3
    assert on_ds["t"] == pytest.approx(-3.4641, abs=1e-3) and on_ds["p"] == pytest.approx(0.0742, abs=1e-4)
    text = _finding(ds, per_variant)["text"]
    assert text.startswith("occupancy (with ego history): driving score (closed loop) 30.000 ± 10.000 with vs "
                           "50.000 ± 0.000 without (difference -20.000;"), text
    # Without a closed loop the ablation reports the non-reactive scores only.
    metrics = lambda config: {c.metric for c in comparisons(config)}  # noqa: E731
    assert {"pdms", "epdms", "driving_score"} <= metrics(AblationConfig(drive_routes=1))
    assert "driving_score" not in metrics(AblationConfig(drive_routes=0)) and "pdms" in metrics(AblationConfig(drive_routes=0))


def test_a_config_written_before_world_version_reads_as_world_1(tmp_path):
    # results/ablation_small's config predates world_version and the drive settings.
    shipped = CHECKOUT / "results" / "ablation_small" / "ablation_config.json"
    assert "world_version" not in json.loads(shipped.read_text())
    read = read_written_config(shipped)
    assert read["world_version"] == 1 and read["drive_routes"] == AblationConfig().drive_routes
    future = tmp_path / "ablation_config.json"
    future.write_text(json.dumps({**json.loads(shipped.read_text()), "world_version": 2}))
    assert read_written_config(future)["world_version"] == 2  # a written value is kept
    future.write_text(json.dumps({**json.loads(shipped.read_text()), "warp": 9}))
    with pytest.raises(ValueError, match="unknown AblationConfig field.*warp"):
        read_written_config(future)


def test_the_committed_version_2_result_is_what_the_readmes_command_runs():
    # results/ablation_v2 (session 12) is quoted in the README as `occvla ablation --out runs/ablation_v2
    # --world-version 2`: its config is that command's, with today's defaults, so a re-run reproduces it.
    shipped = read_written_config(CHECKOUT / "results" / "ablation_v2" / "ablation_config.json")
    expected = json.loads(json.dumps(written_config(CHECKOUT / "runs" / "ablation_v2", AblationConfig(world_version=2))))
    assert shipped == expected


def test_config_is_validated():
    with pytest.raises(ValueError, match="world_version"):
        AblationConfig(world_version=3)
    with pytest.raises(ValueError, match="drive_world_seed"):
        AblationConfig(world_seed=5, drive_world_seed=5)
    AblationConfig(world_seed=5, drive_world_seed=5, drive_routes=0)  # no routes: nothing to hold out
    with pytest.raises(ValueError, match="drive_route_frames"):
        AblationConfig(drive_route_frames=0)
    with pytest.raises(ValueError, match="drive_max_steps"):
        AblationConfig(drive_max_steps=0)
    with pytest.raises(ValueError, match="seeds"):
        AblationConfig(seeds=(0, 0))
    with pytest.raises(ValueError, match="occ_loss_weight"):
        AblationConfig(occ_loss_weight=0.0)
    with pytest.raises(ValueError, match="model_preset"):
        AblationConfig(model_preset="huge")
