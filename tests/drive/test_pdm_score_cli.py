"""`occvla pdm-score` scores open-loop predictions on a written world: the logged future written as the
predictions scores what the logged ego scores (PDMS high, NC = DAC = 1 on every frame), a
constant-velocity variant scores differently, the frames without a 3 s future are counted, not scored;
a file whose tokens are not the dataroot's, or not of the split, is refused naming the token."""

import json

import numpy as np
import pytest

from occvla.cli import main
from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.data.nuscenes_source import open_nuscenes, scene_samples
from occvla.data.occ3d import load_scene_split
from occvla.drive.logged_scene import logged_plan
from occvla.sim.scenario import simulate_scene

from .conftest import TINY_WORLD


def _write_predictions(world, path, split, constant_velocity=False):
    """One line per key frame of the split's scenes, the waypoints from the simulator's truth (the
    logged future; zeros where it has none), as occvla eval writes them."""
    nusc = open_nuscenes(world / "nuscenes", "v1.0-synth")
    names = set(load_scene_split(world / "occ3d", split))
    lines = []
    for record in nusc.scene:
        if record["name"] not in names:
            continue
        sim = simulate_scene(TINY_WORLD["seed"], int(record["name"].rsplit("-", 1)[1]), TINY_WORLD["frames_per_scene"])
        for k, sample in enumerate(scene_samples(nusc, record)):
            if k + FUTURE_STEPS < sim.num_frames:
                plan, speed = logged_plan(sim, k)
            else:
                plan, speed = np.zeros((FUTURE_STEPS, 2)), 0.0
            if constant_velocity:
                plan = np.array([[speed * KEYFRAME_DT_S * (i + 1), 0.0] for i in range(FUTURE_STEPS)])
            lines.append(json.dumps({"sample_token": sample["token"], "waypoints": plan.tolist(), "text": ""}))
    path.write_text("\n".join(lines) + "\n")
    return path


def _score(world, predictions, out):
    return main(["pdm-score", "--predictions", str(predictions), "--dataroot", str(world), "--split", "val",
                 "--out", str(out)])


@pytest.fixture(scope="module")
def logged_scores(tiny_world, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pdm_score")
    assert _score(tiny_world, _write_predictions(tiny_world, tmp / "logged.jsonl", "val"), tmp / "logged") == 0
    return tmp / "logged"


def test_the_logged_future_as_predictions_scores_as_the_logged_ego(logged_scores):
    frames = [json.loads(line) for line in (logged_scores / "frames.jsonl").read_text().splitlines()]
    summary = json.loads((logged_scores / "summary.json").read_text())
    val_scenes = round(TINY_WORLD["scenes"] * TINY_WORLD["val_fraction"])
    assert summary["frames"] == len(frames) == val_scenes * (TINY_WORLD["frames_per_scene"] - FUTURE_STEPS)
    assert summary["unscored"] == val_scenes * FUTURE_STEPS
    for f in frames:
        assert f["prediction"]["v1"]["nc"] == f["prediction"]["v1"]["dac"] == 1.0, f["sample_token"]
        assert f["prediction"]["pdms"] == pytest.approx(f["logged ego (human)"]["pdms"], abs=1e-6)
    assert [f["frame"] for f in frames] == sorted(f["frame"] for f in frames)  # in time order, so EC is defined
    assert summary["pdms"]["prediction"]["PDMS"] > 0.85 and summary["pdms"]["expert"]["EP"] == 1.0
    assert summary["epdms"]["prediction"]["EC frames"] == len(frames) - val_scenes
    assert "| prediction |" in (logged_scores / "summary.md").read_text()


def test_a_constant_velocity_variant_scores_differently(tiny_world, logged_scores, tmp_path):
    assert _score(tiny_world, _write_predictions(tiny_world, tmp_path / "cv.jsonl", "val", True), tmp_path / "cv") == 0
    cv = json.loads((tmp_path / "cv" / "summary.json").read_text())
    logged = json.loads((logged_scores / "summary.json").read_text())
    assert cv["frames"] == logged["frames"]
    assert cv["pdms"]["logged ego (human)"] == logged["pdms"]["logged ego (human)"]  # the same frames, the same human
    assert cv["pdms"]["prediction"]["EP"] != logged["pdms"]["prediction"]["EP"]


def test_a_token_not_in_the_dataroot_or_not_in_the_split_is_refused_naming_it(tiny_world, tmp_path, capsys):
    good = _write_predictions(tiny_world, tmp_path / "val.jsonl", "val").read_text().splitlines()
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join(good + [json.dumps({"sample_token": "f" * 32, "waypoints": [[0.0, 0.0]] * 6})]) + "\n")
    assert _score(tiny_world, bad, tmp_path / "out") == 2
    assert f"sample {'f' * 32!r} is not a key frame of the dataroot" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    train = _write_predictions(tiny_world, tmp_path / "train.jsonl", "train")
    assert _score(tiny_world, train, tmp_path / "out") == 2
    assert "which is not in the split" in capsys.readouterr().err
    short = tmp_path / "short.jsonl"
    short.write_text(json.dumps({"sample_token": json.loads(good[0])["sample_token"], "waypoints": [[0.0, 0.0]] * 5}))
    assert _score(tiny_world, short, tmp_path / "out") == 2
    assert "line 1: field 'waypoints' must be 6 finite (x, y) pairs" in capsys.readouterr().err
