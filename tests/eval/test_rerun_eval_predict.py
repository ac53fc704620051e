"""`occvla eval --rerun` and `occvla predict --rerun` on a micro synthetic world with a tiny random-initialised
OccVLA: the recordings read back with rerun's own reader hold what the model wrote (eval's
predictions.jsonl, predict's JSON and labels.npz) beside the frame's ground truth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occvla.cli import main as occvla_main
from occvla.constants import OCC_FREE_CLASS
from occvla.data.records import read_index, read_record
from occvla.viz import rerun_layers as layers

from ..support.rerun_readback import read_blueprint, read_recording

FRAMES, IMAGE_PX = 3, 48


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> dict[str, Path]:
    from occvla.data.prepare import PrepareSources, prepare_split
    from occvla.data.tokenizer import load_tokenizer
    from occvla.eval.trained_model import save_inference_checkpoint
    from occvla.models.occvla import OccVLA
    from occvla.models.presets import preset

    root = tmp_path_factory.mktemp("rerun_eval")
    assert occvla_main(["synth", "--out", str(root / "world"), "--scenes", "1", "--frames-per-scene", str(FRAMES),
                        "--image-size", str(IMAGE_PX), "--val-fraction", "0", "--seed", "2", "--workers", "1",
                        "--no-progress"]) == 0
    prepare_split(PrepareSources.synthetic(root / "world"), "train", root / "prep")
    torch.manual_seed(0)
    model = OccVLA(preset("tiny").with_tokenizer(load_tokenizer(root / "prep" / "tokenizer")))
    save_inference_checkpoint(model, root / "run", "tiny")
    return {"root": root, "split": root / "prep", "run": root / "run"}


def test_eval_recording_logs_every_evaluated_frame_with_its_prediction_on_the_scene_time_line(setup, tmp_path):
    out, rrd = tmp_path / "eval", tmp_path / "eval.rrd"
    assert occvla_main(["eval", "--split", str(setup["split"]), "--checkpoint", str(setup["run"]), "--out", str(out),
                        "--max-frames", "2", "--max-questions", "1", "--pictures", "0", "--no-occupancy",
                        "--no-progress", "--rerun", str(rrd)]) == 0
    rows = [json.loads(line) for line in (out / "predictions.jsonl").read_text().splitlines()]
    records = [read_record(setup["split"], r["sample_token"]) for r in rows]
    assert len(rows) == 2
    got = read_recording(rrd)
    assert len(got["/world/ego_vehicle"][records[0].scene_name]) == 2
    assert [t[0] for t in got["/text/chain_of_thought"]["TextDocument:text"]] == [r["text"] for r in rows]
    for row, strip in zip(rows, got[f"/{layers.TRAJECTORY}/planned"]["LineStrips3D:strips"], strict=True):
        np.testing.assert_allclose(np.asarray(strip[0])[1:, :2], row["waypoints"], rtol=1e-6)  # after the origin
    predicted = [f"predicted: {r['meta_action']['velocity']}, {r['meta_action']['direction']}" for r in rows]
    assert [t[0].splitlines()[0] for t in got["/text/meta_action"]["TextDocument:text"]] == predicted
    # eval keeps no decoded occupancy per frame: the predicted layer is cleared, never a stale grid
    assert got["/" + layers.OCC_PREDICTED]["Clear:is_recursive"] == [[False], [False]]
    # viz's layout: the 3D world with its eye on the first frame's ego, the cameras, the texts, the metrics
    layout = read_blueprint(rrd)
    assert layout["world"]["class"] == "3D" and layout["world"]["eye"] is not None
    assert {c.name for c in records[0].cameras} | {"meta_action", "chain_of_thought", "metrics"} <= set(layout)


def test_predict_recording_holds_the_decoded_occupancy_and_the_plan(setup, tmp_path, capsys):
    out, rrd = tmp_path / "pred", tmp_path / "pred.rrd"
    assert occvla_main(["predict", "--checkpoint", str(setup["run"]), "--split", str(setup["split"]), "--frame", "1",
                        "--occupancy", "--out", str(out), "--rerun", str(rrd)]) == 0
    result = json.loads(capsys.readouterr().out)
    got = read_recording(rrd)
    voxels = got["/" + layers.OCC_PREDICTED]["Boxes3D:centers"]
    assert len(voxels) == 1 and len(voxels[0]) == result["occupancy"]["occupied_voxels"]
    assert result["occupancy"]["occupied_voxels"] == int((np.load(out / "labels.npz")["semantics"] != OCC_FREE_CLASS).sum())
    np.testing.assert_allclose(np.asarray(got[f"/{layers.TRAJECTORY}/planned"]["LineStrips3D:strips"][0][0])[1:, :2],
                               result["waypoints"], rtol=1e-6)
    assert got["/text/chain_of_thought"]["TextDocument:text"] == [[result["text"]]]
    token = read_index(setup["split"]).entries[1].sample_token
    assert result["source"]["sample_token"] == token


def test_predict_rerun_needs_a_split_frame_and_is_refused_before_the_model_loads(setup, tmp_path, capsys):
    images = [str(tmp_path / f"{i}.jpg") for i in range(6)]
    assert occvla_main(["predict", "--checkpoint", str(tmp_path / "no-run"), "--images", *images, "--ego-state",
                        str(tmp_path / "ego.json"), "--rerun", str(tmp_path / "a.rrd")]) == 2
    assert "--rerun needs --split" in capsys.readouterr().err


def test_without_the_rerun_extra_eval_is_refused_in_one_line_before_it_evaluates(setup, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    out = tmp_path / "eval"
    assert occvla_main(["eval", "--split", str(setup["split"]), "--checkpoint", str(setup["run"]), "--out", str(out),
                        "--max-frames", "1", "--no-progress", "--rerun", str(tmp_path / "e.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'occvla[rerun]'" in err
    assert not out.exists() and not (tmp_path / "e.rrd").exists()
