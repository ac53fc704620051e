"""Reports name paths relative to their run folder or to the checkout (occvla.experiments.report_paths),
so one read on another machine says nothing about the machine it was made on. (The committed reports:
test_committed_paths.py; the demo's and the ablation's own: tests/demo/test_demo.py, test_ablation.py.)"""

from __future__ import annotations

from pathlib import Path

from occvla.experiments.report_paths import CHECKOUT, TRAIN_PATH_FIELDS, portable_fields, portable_path

REPO = Path(__file__).resolve().parents[2]


def test_a_path_inside_the_run_folder_is_written_relative_to_it(tmp_path):
    run = tmp_path / "run"
    assert portable_path(run / "seed_0" / "stage1", run) == "seed_0/stage1"
    assert portable_path(run, run) == "."
    assert portable_path(str(run / "eval") + "/", run) == "eval"


def test_a_path_inside_the_checkout_is_written_relative_to_it(tmp_path):
    assert CHECKOUT == REPO
    assert portable_path(REPO / "base" / "tiny-synthetic" / "vqvae", tmp_path / "run") == "base/tiny-synthetic/vqvae"
    assert portable_path(REPO / "base" / "tiny-synthetic") == "base/tiny-synthetic"


def test_a_path_elsewhere_is_written_as_given(tmp_path):
    assert portable_path(tmp_path / "elsewhere", tmp_path / "run") == (tmp_path / "elsewhere").as_posix()


def test_only_the_named_fields_are_rewritten(tmp_path):
    run = tmp_path / "run"
    config = {"init_from": str(run / "stage1"), "vqvae_from": str(REPO / "base" / "tiny-synthetic" / "vqvae"),
              "backbone_dir": None, "note": str(run / "stage1"), "max_steps": 3}
    assert portable_fields(config, TRAIN_PATH_FIELDS, run) == {
        "init_from": "stage1", "vqvae_from": "base/tiny-synthetic/vqvae", "backbone_dir": None,
        "note": str(run / "stage1"), "max_steps": 3}
