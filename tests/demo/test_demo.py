"""The CI-sized demo: a micro synthetic world, a few optimizer steps per stage, the whole pipeline
(synth -> prepare -> VQ-VAE -> stages 1, 2, 3 -> eval -> report) in one process through `occvla demo`."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
from dataclasses import replace
from pathlib import Path

import pytest
from PIL import Image

from occvla.cli import main as occvla_main
from occvla.demo_cli import add_arguments, config_from_args
from occvla.eval.report import REPORT_SECTIONS
from occvla.experiments.demo import PHASES
from occvla.experiments.demo_config import SHIPPED_BASE, DemoConfig, DemoDriveSettings
from occvla.experiments.pipeline_config import BatchConfig, StageBudget

MICRO = ["--scenes", "2", "--frames-per-scene", "12", "--steps-per-stage", "2", "--global-batch-size", "1",
         "--micro-batch-size", "1", "--eval-max-questions", "2", "--eval-pictures", "1", "--seed", "0",
         "--drive-routes", "1", "--drive-route-frames", "12", "--drive-max-steps", "2"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("demo") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert occvla_main(["demo", "--out", str(out), *MICRO]) == 0
    return out, printed.getvalue()


@pytest.fixture(scope="module")
def demo_run_without_base(tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("demo") / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert occvla_main(["demo", "--out", str(out), *MICRO, "--no-base", "--drive-routes", "0"]) == 0
    return out, printed.getvalue()


@pytest.mark.slow
def test_demo_runs_every_phase_and_prints_a_line_when_each_starts_and_ends(demo_run):
    out, printed = demo_run
    for number, (name, _) in enumerate(PHASES, start=1):
        assert f"[{number}/{len(PHASES)}] {name} ..." in printed
        assert re.search(rf"\[{number}/{len(PHASES)}\] {name} done in [0-9.]+ s \(CPU [0-9.]+ s\)", printed), name
    assert f"report: {out / 'report.md'}" in printed
    config = json.loads((out / "demo_config.json").read_text())
    assert config["steps_per_stage"] == 2 and config["world"]["scenes"] == 2
    # From the shipped base: stage 1 starts from its VLM, stage 2 decodes through its VQ-VAE (not trained here).
    assert config["base"] == str(SHIPPED_BASE) and not (out / "vqvae").exists()
    for stage in ("stage1", "stage2", "stage3", "stage3_no_visual"):
        assert json.loads((out / stage / "config.json").read_text())["max_steps"] == 2
        assert list((out / stage / "checkpoints").glob("step_00000002/manifest.json"))
    assert json.loads((out / "stage1" / "config.json").read_text())["backbone_dir"] == str(SHIPPED_BASE)
    control = json.loads((out / "stage3_no_visual" / "config.json").read_text())
    assert control["use_visual"] is False and control["init_from"] == json.loads(
        (out / "stage3" / "config.json").read_text())["init_from"]
    assert json.loads((out / "stage2" / "config.json").read_text())["vqvae_from"] == str(SHIPPED_BASE / "vqvae")
    # The targets table ends the printout: each target met, not met or not measured.
    table = printed.split("What the model learnt")[1]
    # issue 24's eleven: frames scored, History copy, both-right vs majority and vs ego state, distinct
    # actions, per-class precision, L2 vs constant velocity and vs AD-MLP, the head without the visual
    # vector worse, VQ-VAE reconstruction, car IoU
    assert len(re.findall(r"\| (met|not met|not measured) \|$", table, re.M)) == 11
    assert "| the visual vector does work: the head without it is worse (paired per frame) |" in table
    for reference in ("ego state only", "visible scene + ego state", "majority ("):
        assert f"| {reference}" in table


@pytest.mark.slow
def test_demo_without_the_base_trains_its_own_vqvae_from_random_weights(demo_run_without_base):
    out, printed = demo_run_without_base
    assert json.loads((out / "demo_config.json").read_text())["base"] is None
    assert list((out / "vqvae" / "checkpoints").glob("step_00000002/manifest.json"))
    assert json.loads((out / "stage1" / "config.json").read_text())["backbone_dir"] is None
    assert json.loads((out / "stage2" / "config.json").read_text())["vqvae_from"] == str((out / "vqvae").resolve())
    assert f"[3/{len(PHASES)}] vqvae done" in printed and "What the model learnt" in printed
    assert re.search(r"\] drive done in .*: skipped \(0 routes\)", printed)
    assert "## Closed-loop driving" not in (out / "report.md").read_text() and not (out / "drive").exists()


@pytest.mark.slow
def test_demo_report_holds_every_table_and_picture(demo_run):
    out, _ = demo_run
    report = (out / "report.md").read_text()
    for section in ("## Phases", "## Training", "## Planning beside kinematic baselines",
                    "## What the model learnt, against what needs no model",
                    *(f"#{s}" for s in REPORT_SECTIONS)):
        assert section in report, section
    for stage in ("1", "2", "3"):
        assert re.search(rf"^\| {stage} \| `", report, re.M), stage
    for planner in ("OccVLA", "constant velocity", "stand still"):
        assert re.search(rf"^\| {planner} \| [0-9.]+ \|", report, re.M), planner
    # Table 4's occupancy column follows the checkpoint lineage: stage 3 <- stage 2 (occupancy) <- stage 1.
    table4 = report.split("Table 4")[1].split("###")[0]
    assert re.search(r"^\| OccVLA \(tiny, step 2\) \| ✓ \|", table4, re.M)
    pictures = [p for p in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report) if not p.startswith("drive/")]
    assert len(pictures) == 3 and all(p.startswith("eval/pictures/") for p in pictures)
    kinds = {Path(p).stem.rsplit("_", 1)[1] for p in pictures}
    assert kinds == {"views", "bev", "voxels3d"}
    for picture in pictures:
        with Image.open(out / picture) as image:
            assert image.format == "PNG"
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert {"l2_mean_upto_avg_m", "l2_at_avg_m", "occ_miou_pct", "meta_overall_acc_pct"} <= set(metrics["scalars"])


@pytest.mark.slow
def test_demo_drives_its_model_closed_loop_beside_the_expert_and_the_baselines(demo_run):
    out, printed = demo_run
    assert re.search(r"\] drive done in .*: expert DS [0-9.]+; cv DS [0-9.]+; admlp DS [0-9.]+; occvla:", printed)
    report = (out / "report.md").read_text()
    section = report.split("## Closed-loop driving")[1].split("\n## ")[0]
    assert "World seed 101" in section and "1 routes of 12 logged steps, at most 2 closed-loop steps" in section
    for policy in ("expert", "cv", "admlp", "occvla:"):
        assert re.search(rf"^\| {policy}\S* \| 1 \| [0-9.]+ ± [0-9.]+ \|", section, re.M), policy
    gif = re.search(r"!\[closed loop\]\((drive/occvla/videos/w101-s0000\.gif)\)", section).group(1)
    with Image.open(out / gif) as image:
        assert image.format == "GIF" and image.n_frames == 2  # one frame per closed-loop step
    model = json.loads((out / "drive" / "occvla" / "routes" / "w101-s0000.json").read_text())
    assert model["timing"]["steps"] <= 2 and model["timing"]["render_s_per_step"] > 0


def test_demo_drive_settings_are_validated():
    with pytest.raises(ValueError, match="DemoConfig.drive.world_seed must differ from the world the demo trains on"):
        DemoConfig(drive=DemoDriveSettings(world_seed=0))
    with pytest.raises(ValueError, match=r"DemoConfig.drive.route_frames must be an int in \[1, 40\]"):
        DemoConfig(drive=DemoDriveSettings(route_frames=41))
    with pytest.raises(ValueError, match="DemoConfig.drive.routes must be a non-negative int"):
        DemoConfig(drive=DemoDriveSettings(routes=-1))
    assert DemoConfig(drive=DemoDriveSettings(routes=0, world_seed=0)).drive.routes == 0  # skipped: any seed


@pytest.mark.slow
def test_demo_report_names_no_path_of_the_machine_it_was_made_on(demo_run):
    """Paths relative to the run folder or to the checkout (occvla.experiments.report_paths)."""
    out, _ = demo_run
    report = (out / "report.md").read_text()
    for machine in (str(out.resolve().parent), str(SHIPPED_BASE.parents[1])):
        assert machine not in report, machine
    assert "the base's (base/tiny-synthetic/vqvae)" in report and "from the base `base/tiny-synthetic`" in report
    assert "- split: `prepared/val`" in report and "- checkpoint: `stage3/checkpoints/step_00000002`" in report


def test_demo_refuses_a_non_empty_run_directory(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    assert occvla_main(["demo", "--out", str(tmp_path), *MICRO]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "keep.txt").is_file()


def test_demo_config_fails_with_a_clear_message():
    with pytest.raises(ValueError, match="DemoConfig.stage2.steps must be a positive int"):
        DemoConfig(stage2=StageBudget(steps=0))
    with pytest.raises(ValueError, match="DemoConfig.steps_per_stage must be a non-negative int"):
        DemoConfig(steps_per_stage=-1)
    with pytest.raises(ValueError, match="DemoConfig.stage1.lr must be a number in"):
        DemoConfig(stage1=StageBudget(steps=1, lr=2.0))
    with pytest.raises(ValueError, match="DemoConfig.world.scenes must be a positive int"):
        DemoConfig(world=replace(DemoConfig().world, scenes=0))
    with pytest.raises(ValueError, match="DemoConfig.eval.max_questions must be a non-negative int"):
        DemoConfig(eval=replace(DemoConfig().eval, max_questions=-1))


def test_demo_steps_and_learning_rates_per_stage():
    c = DemoConfig(vqvae=StageBudget(5, 0.0), stage1=StageBudget(6, 3e-3), stage2=StageBudget(7, 2e-3),
                   stage3=StageBudget(8, 0.0))
    assert [c.steps(k) for k in ("vqvae", "1", "2", "3")] == [5, 6, 7, 8]
    assert [c.lr(k) for k in ("vqvae", "1", "2", "3")] == [0.0, 3e-3, 2e-3, 0.0]
    uniform = DemoConfig(steps_per_stage=2, stage3=StageBudget(8))
    assert [uniform.steps(k) for k in ("vqvae", "1", "2", "3")] == [2, 2, 2, 2]
    assert uniform.budget("1") == StageBudget(2, 1e-3)
    with pytest.raises(ValueError, match="global_batch_size \\(3\\) must be a multiple of micro_batch_size \\(2\\)"):
        DemoConfig(batch=BatchConfig(global_size=3, micro_size=2))


def test_demo_cli_defaults_are_the_config_defaults_and_flags_fill_their_groups():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from_args(parser.parse_args(["--out", "x"])) == DemoConfig()
    flags = parser.parse_args(["--out", "x", "--scenes", "3", "--seed", "5", "--stage-2-steps", "9", "--stage-1-lr",
                               "0.002", "--global-batch-size", "6", "--micro-batch-size", "3", "--eval-pictures", "0",
                               "--workers", "2", "--cot-repeats", "4", "--steps-per-stage", "1",
                               "--drive-routes", "0", "--drive-max-steps", "7"])
    c = config_from_args(flags)
    assert (c.world.scenes, c.world.seed, c.world.workers) == (3, 5, 2)
    assert c.stage2 == StageBudget(9, 1e-3) and c.stage1 == StageBudget(200, 0.002)
    assert c.batch == BatchConfig(6, 3) and c.eval.pictures == 0 and c.cot_repeats == 4 and c.steps_per_stage == 1
    assert c.drive == DemoDriveSettings(routes=0, max_steps=7)
