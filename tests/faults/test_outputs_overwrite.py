"""`--overwrite` replaces only a folder the same command wrote (its `.occvla-output.json`), never one that
is, holds or lies inside one of the command's inputs; every refusal names the folder and why, and
leaves the inputs and the folder as they were."""

from __future__ import annotations

import json

import pytest

from occvla.cli import main
from occvla.output_dir import MARKER_FILE

from .outputs_faults import changes, copy_tree, tree_state


def _prepare_args(world, out, *extra) -> list[str]:
    return ["prepare", "--synthetic", str(world), "--split", "train", "--out", str(out), *extra]


def test_prepare_overwrite_onto_its_own_world_is_refused_and_the_world_is_intact(fault_world, tmp_path, capsys):
    world = copy_tree(fault_world["world"], tmp_path / "world")
    before = tree_state(tmp_path)
    assert main(_prepare_args(world, world, "--overwrite")) == 2
    err = capsys.readouterr().err
    assert f"{world}: --overwrite refused: it contains the nuScenes dataroot ({world / 'nuscenes'})" in err
    assert changes(before, tree_state(tmp_path)) == {}


def test_prepare_overwrite_into_a_folder_inside_its_world_is_refused(fault_world, tmp_path, capsys):
    world = copy_tree(fault_world["world"], tmp_path / "world")
    before = tree_state(tmp_path)
    assert main(_prepare_args(world, world / "occ3d" / "gts", "--overwrite")) == 2
    assert "--overwrite refused: it lies inside the Occ3D root" in capsys.readouterr().err
    assert changes(before, tree_state(tmp_path)) == {}


def test_eval_overwrite_onto_the_checkpoint_run_is_refused_and_the_run_is_intact(fault_world, fault_run, tmp_path,
                                                                                capsys):
    run = copy_tree(fault_run, tmp_path / "run")
    before = tree_state(tmp_path)
    assert main(["eval", "--split", str(fault_world["val"]), "--checkpoint", str(run), "--out", str(run),
                 "--overwrite", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{run}: --overwrite refused: it contains --checkpoint ({run / 'checkpoints'}" in err
    assert changes(before, tree_state(tmp_path)) == {}


def _command_args(command: str, fault_world, fault_run, out) -> list[str]:
    return {
        "synth": ["synth", "--out", str(out), "--scenes", "2", "--frames-per-scene", "2", "--workers", "1",
                  "--no-progress"],
        "prepare": _prepare_args(fault_world["world"], out),
        "eval": ["eval", "--split", str(fault_world["val"]), "--checkpoint", str(fault_run), "--out", str(out),
                 "--no-progress"],
        "demo": ["demo", "--out", str(out)],
        "ablation": ["ablation", "--out", str(out)],
    }[command]


@pytest.mark.parametrize("command", ["synth", "prepare", "eval", "demo", "ablation"])
def test_overwrite_of_a_folder_without_the_marker_is_refused(command, fault_world, fault_run, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("months of work")
    before = tree_state(tmp_path)
    assert main([*_command_args(command, fault_world, fault_run, out), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert f"{out}: --overwrite refused: it has no {MARKER_FILE}, so `occvla {command}` did not write it" in err
    assert changes(before, tree_state(tmp_path)) == {}


def test_overwrite_of_another_commands_folder_is_refused(fault_world, tmp_path, capsys):
    split = copy_tree(fault_world["train"], tmp_path / "train")  # written by prepare
    before = tree_state(tmp_path)
    assert main(["synth", "--out", str(split), "--scenes", "2", "--frames-per-scene", "2", "--workers", "1",
                 "--overwrite", "--no-progress"]) == 2
    assert f"{split}: --overwrite refused: `occvla prepare` wrote it, not `occvla synth`" in capsys.readouterr().err
    assert changes(before, tree_state(tmp_path)) == {}


def test_overwrite_with_an_unreadable_marker_is_refused_naming_the_marker(fault_world, tmp_path, capsys):
    split = copy_tree(fault_world["train"], tmp_path / "train")
    (split / MARKER_FILE).write_text("{not json")
    assert main(_prepare_args(fault_world["world"], split, "--overwrite")) == 2
    assert f"its marker {split / MARKER_FILE} is unreadable" in capsys.readouterr().err


def test_overwrite_replaces_a_split_prepare_wrote_and_the_result_is_complete(fault_world, tmp_path, capsys):
    out = copy_tree(fault_world["train"], tmp_path / "train")
    (out / "frames" / "left-from-before.json").write_text("{}")
    assert main(_prepare_args(fault_world["world"], out, "--overwrite")) == 0
    assert json.loads((out / MARKER_FILE).read_text())["command"] == "prepare"
    assert not (out / "frames" / "left-from-before.json").exists()  # replaced whole, not merged
    assert (out / "summary.json").read_bytes() == (fault_world["train"] / "summary.json").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train"]  # no temporary, no lock left beside it


# --- an input overlapping a folder the same command wrote: refused by the input rule alone ------------------
# The cases above also fail the marker rule (the world is synth's, not prepare's), so they would still be
# refused, with another message, if the input rule were gone. Here the marker is the command's own: only
# the input rule stands between --overwrite and deleting the inputs.

@pytest.mark.parametrize(("relation", "out_of_world"), [
    ("contains", ""), ("is", "nuscenes"), ("lies inside", "nuscenes/v1.0-synth")])
def test_prepare_overwrite_of_its_own_folder_overlapping_its_dataroot_is_refused(relation, out_of_world,
                                                                                 fault_world, tmp_path, capsys):
    outer = tmp_path / "outer"
    world = copy_tree(fault_world["world"], outer / "world")
    out = world / out_of_world if out_of_world else outer
    (out / MARKER_FILE).write_text(json.dumps({"command": "prepare", "format": 1}) + "\n")
    before = tree_state(tmp_path)
    assert main(_prepare_args(world, out, "--overwrite")) == 2
    err = capsys.readouterr().err
    assert f"{out}: --overwrite refused: it {relation} the nuScenes dataroot ({world / 'nuscenes'})" in err
    assert changes(before, tree_state(tmp_path)) == {}


def test_eval_overwrite_of_its_own_folder_holding_its_split_is_refused_and_the_split_is_intact(
        fault_world, fault_run, tmp_path, capsys):
    out = tmp_path / "evaluation"
    split = copy_tree(fault_world["val"], out / "val")
    (out / MARKER_FILE).write_text(json.dumps({"command": "eval", "format": 1}) + "\n")
    before = tree_state(tmp_path)
    assert main(["eval", "--split", str(split), "--checkpoint", str(fault_run), "--out", str(out), "--overwrite",
                 "--no-progress"]) == 2
    assert f"{out}: --overwrite refused: it contains --split ({split})" in capsys.readouterr().err
    assert changes(before, tree_state(tmp_path)) == {}
