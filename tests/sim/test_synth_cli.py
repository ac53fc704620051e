"""The command: bad arguments fail clearly; an interrupted run leaves nothing that looks complete;
the side files (truth, lanes, meta) are there and consistent."""

import json
from pathlib import Path

import pytest

from occvla.cli import main
from occvla.core.meta_action import DirectionAction, VelocityAction
from occvla.sim import synth
from occvla.sim.synth import META_FILE, SynthConfig
from occvla.sim.synth_cli import parse_image_size


@pytest.mark.parametrize(
    ("field", "value"),
    [("scenes", 0), ("frames_per_scene", 1), ("image_size", 8), ("image_size", 4096), ("image_size", (1600, 2000)),
     ("image_size", (1600, 900, 3)), ("image_size", "1600x900"), ("seed", -1), ("workers", 0),
     ("val_fraction", 1.0), ("val_fraction", -0.1)],
)
def test_bad_config_names_the_field(tmp_path, field, value):
    with pytest.raises(ValueError, match=field):
        SynthConfig(out=tmp_path / "w", **{field: value})


def test_bad_cli_args_exit_2_with_message(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "w"), "--image-size", "8", "--no-progress"]) == 2
    assert "image_size" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
    (tmp_path / "exists").mkdir()
    assert main(["synth", "--out", str(tmp_path / "exists"), "--scenes", "1", "--no-progress"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "no" / "parent"), "--no-progress"]) == 2
    assert main(["synth", "--out", str(tmp_path / "w"), "--image-size", "1600x", "--no-progress"]) == 2
    assert "image_size must be N or WIDTHxHEIGHT" in capsys.readouterr().err


def test_image_size_is_a_side_or_width_x_height():
    assert parse_image_size("112") == 112 and parse_image_size("1600x900") == (1600, 900)
    assert SynthConfig(out=Path("w"), image_size=(1600, 900)).image_wh == (1600, 900)
    assert SynthConfig(out=Path("w"), image_size=112).image_wh == (112, 112)


def test_interrupted_run_leaves_no_complete_looking_dir(tmp_path, monkeypatch, micro):
    real = synth.build_scene
    calls = []

    def dying(cfg, index, root, split):
        calls.append(index)
        if index == 1:
            # the first scene's files exist in the temporary tree, but it has no completion marker
            assert not (root / META_FILE).exists()
            raise KeyboardInterrupt
        return real(cfg, index, root, split)

    monkeypatch.setattr(synth, "build_scene", dying)
    with pytest.raises(KeyboardInterrupt):
        synth.synthesize(SynthConfig(out=tmp_path / "w", workers=1, **micro), progress=False)
    assert calls == [0, 1]
    assert list(tmp_path.iterdir()) == []  # neither DIR nor the temporary sibling is left


def test_truth_lanes_and_meta_files(world, micro):
    rows = [json.loads(line) for line in (world / "synth_truth.jsonl").read_text().splitlines()]
    assert len(rows) == micro["scenes"] * micro["frames_per_scene"]
    velocities = {v.text for v in VelocityAction}
    directions = {d.text for d in DirectionAction}
    for row in rows:
        assert row["velocity_intent"] in velocities and row["direction_intent"] in directions
        assert row["features"] and all(isinstance(v, float) for v in row["features"].values())
    assert [r["frame_index"] for r in rows[: micro["frames_per_scene"]]] == list(range(micro["frames_per_scene"]))
    lanes = json.loads((world / "synth_lanes.json").read_text())
    assert set(lanes) == {r["scene_name"] for r in rows}
    for scene_lanes in lanes.values():
        ids = {lane["lane_id"] for lane in scene_lanes}
        for lane in scene_lanes:
            assert lane["turn"] in {"left", "right", "straight", "none"}
            assert len(lane["centerline_xy"]) >= 2
            for key in ("left_neighbor", "right_neighbor"):
                assert lane[key] is None or lane[key] in ids
    meta = json.loads((world / META_FILE).read_text())
    assert meta["seed"] == micro["seed"] and meta["counts"]["frames"] == len(rows)
    assert meta["args"] == {**{k: micro[k] for k in ("scenes", "frames_per_scene", "image_size", "seed", "val_fraction")},
                            "world_version": 1}  # the default; a world written before it existed is version 1
