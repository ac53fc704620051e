"""`occvla predict` at its boundaries: the ego-state JSON (any JSON value: a state or a named error;
velocities that would overflow the planner refused), outputs checked finite before anything is
written, `--out` checked before the model loads, a corrupt or a VQ-VAE checkpoint refused in words
for the caller. Exit status 2 for each, and nothing written."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from occvla.cli import main
from occvla.data.errors import DataFormatError
from occvla.eval.predict import EgoState, read_ego_state
from occvla.models.occvla import OccVLA

from .boundaries_world import copy_tree, micro_prepared, tiny_run

GOOD_EGO = {"ego_history": [[-4.0, 0.0], [-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0]], "velocity": [2.0, 0.0],
            "acceleration": [0.0, 0.0]}


def _images(folder: Path) -> list[str]:
    paths = [folder / f"view{i}.png" for i in range(6)]
    for path in paths:
        Image.new("RGB", (112, 112), (90, 90, 90)).save(path)
    return [str(p) for p in paths]


def _predict(tmp_path: Path, ego: dict, run: Path | None = None, out: Path | None = None) -> int:
    ego_file = tmp_path / "ego.json"
    ego_file.write_text(json.dumps(ego))
    args = ["predict", "--checkpoint", str(run or tiny_run()), "--images", *_images(tmp_path),
            "--ego-state", str(ego_file)]
    return main(args + (["--out", str(out)] if out is not None else []))


@pytest.mark.parametrize(("field", "value", "message"), [
    ("velocity", [1e300, 1e300], "velocity: [1e+300, 1e+300] is longer than 100 m/s"),
    ("acceleration", [True, 0.0], "acceleration: expected [x, y] numbers, got [True, 0.0]"),
    ("ego_history", [[0, 0]] * 3 + [[0, False]], "ego_history[3]: expected [x, y] numbers, got [0, False]"),
])
def test_an_ego_state_the_planner_cannot_take_is_refused_naming_file_and_field(tmp_path, capsys, field, value,
                                                                               message):
    out = tmp_path / "out"
    assert _predict(tmp_path, {**GOOD_EGO, field: value}, out=out) == 2
    assert f"{tmp_path / 'ego.json'}: {message}" in capsys.readouterr().err
    assert not out.exists()


def test_non_finite_waypoints_are_refused_before_anything_is_printed_or_written(tmp_path, capsys, monkeypatch):
    real_predict = OccVLA.predict

    def predict_nan(self, batch, with_occupancy=False, max_new_tokens=None):
        pred = real_predict(self, batch, with_occupancy, max_new_tokens=2)
        return replace(pred, waypoints_BT2=torch.full_like(pred.waypoints_BT2, float("nan")))

    monkeypatch.setattr(OccVLA, "predict", predict_nan)
    out = tmp_path / "out"
    assert _predict(tmp_path, GOOD_EGO, out=out) == 2
    captured = capsys.readouterr()
    assert "the planning head's waypoints are not finite" in captured.err and captured.out == ""
    assert not (out / "prediction.json").exists()


def test_out_an_existing_file_is_refused_before_the_model_loads(tmp_path, capsys, monkeypatch):
    def must_not_load(*args, **kwargs):
        raise AssertionError("the model was loaded")

    monkeypatch.setattr("occvla.eval.trained_model.load_trained_model", must_not_load)
    taken = tmp_path / "taken.json"
    taken.write_text("keep me")
    for out in (taken, taken / "sub"):
        assert _predict(tmp_path, GOOD_EGO, out=out) == 2
        assert f"--out {out}: {taken} exists and is not a folder" in capsys.readouterr().err
    assert taken.read_text() == "keep me"


def test_a_corrupt_checkpoint_is_refused_in_words_for_predict_not_for_resume(tmp_path, capsys):
    run = copy_tree(tiny_run(), tmp_path / "run")
    [checkpoint] = (run / "checkpoints").iterdir()
    weights = checkpoint / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    assert _predict(tmp_path, GOOD_EGO, run=run) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {checkpoint} is corrupt: model.safetensors does not match its SHA-256" in err
    assert "holds no older checkpoint" in err and "resume" not in err.lower()


@pytest.mark.parametrize("manifest", [{"format": "occvla-checkpoint-v1"}, ["model.safetensors"]])
def test_a_manifest_without_files_is_refused_naming_it(tmp_path, capsys, manifest):
    run = copy_tree(tiny_run(), tmp_path / "run")
    [checkpoint] = (run / "checkpoints").iterdir()
    (checkpoint / "manifest.json").write_text(json.dumps(manifest))
    assert _predict(tmp_path, GOOD_EGO, run=run) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {checkpoint} is corrupt: manifest.json" in err
    assert ("field 'files' must map every file" in err) if isinstance(manifest, dict) else ("holds a list" in err)


def test_predict_and_eval_on_a_vqvae_run_say_what_it_is(tmp_path, capsys):
    from occvla.models.checkpoint import TrainerState
    from occvla.models.config_io import config_to_json
    from occvla.models.presets import preset
    from occvla.models.vqvae import SceneVQVAE
    from occvla.train.checkpoint import save_checkpoint

    config = preset("tiny").vqvae
    model = SceneVQVAE(config)
    run = tmp_path / "vqvae_run"
    save_checkpoint(run / "checkpoints", model, torch.optim.SGD(model.parameters(), lr=0.0),
                    TrainerState(step=1, samples_seen=1, world_size=1, schedule={}, config={"stage": "vqvae"}),
                    keep_last=1, model_config_json=config_to_json(config))
    assert _predict(tmp_path, GOOD_EGO, run=run) == 2
    assert "this is a VQ-VAE run, not an OccVLA checkpoint" in capsys.readouterr().err
    assert main(["eval", "--split", str(micro_prepared() / "val"), "--checkpoint", str(run), "--out",
                 str(tmp_path / "eval"), "--no-progress"]) == 2
    assert "this is a VQ-VAE run, not an OccVLA checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "eval").exists()


# --- any JSON value in any ego-state field --------------------------------------------------------

_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**400), 10**400) | st.floats() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=10,
)
_FIELDS = ("ego_history", "velocity", "acceleration", "past_meta_action")


@settings(derandomize=True, database=None, max_examples=300, deadline=None)
@given(field=st.sampled_from(_FIELDS), value=_JSON, inner=st.booleans(), whole=_JSON, use_whole=st.booleans())
def test_any_json_ego_state_gives_a_finite_state_or_a_data_format_error(tmp_path_factory, field, value, inner, whole,
                                                                        use_whole):
    content = whole if use_whole else {**GOOD_EGO, field: value}
    if inner and not use_whole and field in ("velocity", "acceleration"):
        content[field] = [value, 0.0]  # one component at a time too
    path = tmp_path_factory.getbasetemp() / "ego_fuzz.json"
    path.write_text(json.dumps(content))
    try:
        state = read_ego_state(path)
    except DataFormatError as exc:
        assert str(exc).startswith(str(path))
        return
    assert isinstance(state, EgoState)
    numbers = [v for p in (*state.history_T2, state.velocity, state.acceleration) for v in p]
    assert all(isinstance(v, float) and abs(v) <= 1000.0 for v in numbers)
