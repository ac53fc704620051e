"""The experiment pipeline's typed stage configs are the same TrainConfigs the demo and the ablation
used to build from `--set key=value` strings (issue 12: a behaviour-preserving refactor), and the
pipeline's modules import at the top, with no circle between the ablation and its report."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import pytest

import occvla.experiments as experiments
from occvla.experiments import pipeline
from occvla.experiments.ablation_config import AblationConfig
from occvla.experiments.ablation_plan import plan_runs, seed_dir
from occvla.experiments.demo_config import STAGE_DIRS, STAGE_KEYS, DemoConfig
from occvla.experiments.pipeline_config import SHIPPED_BASE, BatchConfig, StageBudget
from occvla.models.stage import Stage
from occvla.train.loop import TrainResult
from occvla.train.stages import resolve_config


def _old_budget(steps: int, batch: BatchConfig, seed: int) -> list[str]:
    """The nine overrides both the demo and the ablation wrote before the pipeline (cc5a2a16)."""
    return [f"max_steps={steps}", f"global_batch_size={batch.global_size}", f"micro_batch_size={batch.micro_size}",
            f"seed={seed}", f"checkpoint_every={steps}", "keep_last=1", "val_every=0", "val_batches=1",
            f"optim.warmup_steps={max(1, steps // 10)}"]


@pytest.mark.parametrize("config", [DemoConfig(), DemoConfig(steps_per_stage=3, stage2=StageBudget(40, 0.0))])
def test_demo_stage_configs_equal_the_old_set_overrides(tmp_path, config):
    out = tmp_path / "run"
    extra = {
        "vqvae": ({}, []),
        "1": (pipeline.cot_mixture(config.cot_repeats), [f"text_task_repeats={{cot: {config.cot_repeats}}}"]),
        "2": ({**pipeline.cot_mixture(config.cot_repeats),
               **pipeline.lineage(out / "stage1", vqvae_from=out / "vqvae")},
              [f"text_task_repeats={{cot: {config.cot_repeats}}}", f"init_from={out.resolve() / 'stage1'}",
               f"vqvae_from={out.resolve() / 'vqvae'}"]),
        "3": (pipeline.lineage(out / "stage2"), [f"init_from={out.resolve() / 'stage2'}"]),
    }
    for key in STAGE_KEYS:
        fields, strings = extra[key]
        lr = [f"optim.lr={config.lr(key)}"] if config.lr(key) else []
        old = resolve_config(config.model_preset, Stage.parse(key),
                             lr + _old_budget(config.steps(key), config.batch, config.world.seed) + strings)
        new = pipeline.stage_config(config.model_preset, Stage.parse(key), config.budget(key), config.batch,
                                    config.world.seed, **fields)
        assert new == old, STAGE_DIRS[key]


def test_ablation_plan_configs_equal_the_old_set_overrides(tmp_path):
    config = AblationConfig(seeds=(0, 3), stage2_lr=0.0, occ_loss_weight=0.5, cot_repeats=2, base=None)
    out = tmp_path.resolve()
    runs = plan_runs(tmp_path, config)
    assert [(r.seed, r.name) for r in runs][:8] == [(0, n) for n in (
        "vqvae", "stage1", "stage2_occ", "stage2_no_occ", "stage3_occ_hist", "stage3_occ_no_hist",
        "stage3_no_occ_hist", "stage3_no_occ_no_hist")]
    batch = BatchConfig(config.global_batch_size, config.micro_batch_size)
    text = [f"text_task_repeats={{cot: {config.cot_repeats}}}"]
    for run in runs:
        base = seed_dir(out, run.seed)
        if run.name == "vqvae":
            strings = _old_budget(config.vqvae_steps, batch, run.seed)
        elif run.name == "stage1":
            strings = _old_budget(config.stage1_steps, batch, run.seed) + text + [f"optim.lr={config.stage1_lr}"]
        elif run.name.startswith("stage2"):
            weight = config.occ_loss_weight if run.name == "stage2_occ" else 0.0
            strings = _old_budget(config.stage2_steps, batch, run.seed) + text + [
                f"init_from={base / 'stage1'}", f"vqvae_from={base / 'vqvae'}", f"occ_loss_weight={weight}"]
            assert run.switches == (f"occ_loss_weight={weight}",)
        else:
            history = not run.name.endswith("no_hist")
            stage2 = "stage2_occ" if run.name.startswith("stage3_occ") else "stage2_no_occ"
            strings = _old_budget(config.stage3_steps, batch, run.seed) + [
                f"init_from={base / stage2}", f"use_ego_history={str(history).lower()}", f"optim.lr={config.stage3_lr}"]
            assert run.switches == (f"use_ego_history={str(history).lower()}",)
        assert run.config == resolve_config(config.model_preset, run.stage, strings), (run.seed, run.name)


def test_ablation_plan_from_a_base_trains_no_vqvae_and_starts_every_seed_from_the_base(tmp_path):
    config = AblationConfig(seeds=(0, 3), base=str(SHIPPED_BASE))
    runs = plan_runs(tmp_path, config)
    assert [r.name for r in runs if r.seed == 0] == ["stage1", "stage2_occ", "stage2_no_occ", "stage3_occ_hist",
                                                      "stage3_occ_no_hist", "stage3_no_occ_hist", "stage3_no_occ_no_hist"]
    for run in runs:
        base_fields = (run.config.backbone_dir, run.config.vqvae_from)
        if run.name == "stage1":
            assert base_fields == (str(SHIPPED_BASE.resolve()), None)
        elif run.name.startswith("stage2"):
            assert base_fields == (None, str((SHIPPED_BASE / "vqvae").resolve()))
            assert run.config.init_from == str(seed_dir(tmp_path.resolve(), run.seed) / "stage1")
        else:
            assert base_fields == (None, None)
    # Everything else is the random-start plan's, run by run.
    random_start = {(r.seed, r.name): r.config for r in plan_runs(tmp_path, AblationConfig(seeds=(0, 3), base=None))}
    for run in runs:
        expected = random_start[(run.seed, run.name)]
        if run.name == "stage1":
            expected = replace(expected, backbone_dir=str(SHIPPED_BASE.resolve()))
        elif run.name.startswith("stage2"):
            expected = replace(expected, vqvae_from=str((SHIPPED_BASE / "vqvae").resolve()))
        assert run.config == expected, (run.seed, run.name)


def test_the_ablation_refuses_a_base_folder_without_its_vqvae(tmp_path):
    with pytest.raises(ValueError, match=r"AblationConfig.base: .* is not a base folder \(no vqvae/"):
        AblationConfig(base=str(tmp_path))


def test_stage_config_keeps_the_named_learning_rate_at_zero_and_sets_fields_last():
    named = resolve_config("tiny", Stage.PLANNING_HEAD)
    config = pipeline.stage_config("tiny", Stage.PLANNING_HEAD, StageBudget(25), BatchConfig(2, 1), 7,
                                   use_ego_history=False)
    assert config.optim.lr == named.optim.lr and config.optim.warmup_steps == 2
    assert (config.max_steps, config.checkpoint_every, config.seed, config.use_ego_history) == (25, 25, 7, False)
    with pytest.raises(ValueError, match="TrainConfig.global_batch_size"):
        pipeline.stage_config("tiny", Stage.VQVAE, StageBudget(5), BatchConfig(3, 2), 0)


# The experiment modules below the CLIs: every import at the top (the CLIs' run() may import late,
# so that --help does not load torch).
_TOP_LEVEL_ONLY = ("pipeline.py", "pipeline_config.py", "demo.py", "demo_config.py", "demo_report.py",
                   "ablation.py", "ablation_config.py", "ablation_plan.py", "ablation_report.py")


@pytest.mark.parametrize("name", _TOP_LEVEL_ONLY)
def test_experiment_modules_import_only_at_the_top(name):
    tree = ast.parse((Path(experiments.__file__).parent / name).read_text())
    late = [f"line {node.lineno}" for function in ast.walk(tree)
            if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef))
            for node in ast.walk(function) if isinstance(node, (ast.Import, ast.ImportFrom))]
    assert not late, late


def test_the_ablation_report_does_not_import_the_ablation_runner():
    tree = ast.parse((Path(experiments.__file__).parent / "ablation_report.py").read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert "occvla.experiments.ablation" not in imported


def test_stage_2_takes_the_bases_occupancy_stream_only_where_the_base_ships_one(tmp_path):
    from occvla.experiments.base_stream import STREAM_DIR
    from occvla.experiments.pipeline import base_stream, lineage

    assert base_stream(None) is None and base_stream(tmp_path) is None
    (tmp_path / STREAM_DIR).mkdir()
    assert base_stream(tmp_path) == tmp_path / STREAM_DIR
    fields = lineage(tmp_path / "s1", occ_stream_from=base_stream(tmp_path))
    assert fields["occ_stream_from"] == str((tmp_path / STREAM_DIR).resolve()) and "vqvae_from" not in fields


def test_the_loss_summary_averages_the_first_and_last_tenth_of_the_steps():
    # One small batch's loss is noise: a run whose loss halves can end on a batch above its first one,
    # as seed 0's stage 3 of the v2 ablation did (single steps 0.61 -> 2.21, tenths 1.21 -> 0.66).
    losses = {step: (3.0 if step % 10 == 0 else 1.0) * (2.0 if step <= 10 else 1.0) for step in range(1, 101)}
    losses[1], losses[100] = 0.5, 9.0
    first, last = pipeline.loss_window_means(losses)
    assert first == pytest.approx((0.5 + 2.0 * 8 + 6.0) / 10) and last == pytest.approx((1.0 * 9 + 9.0) / 10)
    assert pipeline.loss_window_means({7: 2.5}) == (2.5, 2.5) and pipeline.loss_window_means({}) is None
    assert pipeline.loss_change(TrainResult(Path("x"), 0, None)) == ""
