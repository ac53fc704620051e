"""`occvla drive` end to end (what CI runs: one short route through the CLI), `--resume`, bad input,
and an OccVLA checkpoint driving closed-loop on rendered cameras."""

import dataclasses
import json

import numpy as np

from occvla.cli import main as occvla_main
from occvla.drive.closed_loop import run_route
from occvla.drive.drive_policies import OccVLADrivePolicy
from occvla.drive.driving_score import RouteEnd
from occvla.drive.routes import route_of_scene

ROUTE = ["--world-seed", "101", "--routes", "1", "--route-frames", "12"]


def test_one_route_end_to_end_then_resume_skips_it(tmp_path, capsys):
    out = tmp_path / "drive"
    assert occvla_main(["drive", *ROUTE, "--policy", "expert", "--out", str(out), "--video"]) == 0
    record = json.loads((out / "routes" / "w101-s0000.json").read_text())
    assert record["policy"] == "expert" and record["end"] == "completed" and record["infractions"] == []
    assert record["scores"]["driving_score"] == 100.0 and record["timing"]["steps"] > 0
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["routes"] == 1 and summary["success_rate_pct"] == 100.0
    assert "| expert | 1 |" in (out / "summary.md").read_text()
    assert (out / "videos" / "w101-s0000.gif").stat().st_size > 0
    capsys.readouterr()
    before = (out / "routes" / "w101-s0000.json").stat().st_mtime_ns
    assert occvla_main(["drive", *ROUTE, "--policy", "expert", "--out", str(out), "--resume"]) == 0
    assert "finished earlier, skipped" in capsys.readouterr().err
    assert (out / "routes" / "w101-s0000.json").stat().st_mtime_ns == before
    # without --resume a folder with finished routes is refused; another policy's folder too
    assert occvla_main(["drive", *ROUTE, "--policy", "expert", "--out", str(out)]) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert occvla_main(["drive", *ROUTE, "--policy", "cv", "--out", str(out), "--resume"]) == 2
    assert "written by policy 'expert'" in capsys.readouterr().err


def test_bad_policies_are_clear_errors(tmp_path, capsys):
    assert occvla_main(["drive", *ROUTE, "--policy", "nonsense", "--out", str(tmp_path / "a")]) == 2
    assert "not one of expert, cv, admlp" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert occvla_main(["drive", *ROUTE, "--policy", str(tmp_path / "empty"), "--out", str(tmp_path / "b")]) == 2
    assert str(tmp_path / "empty") in capsys.readouterr().err
    assert occvla_main(["drive", *ROUTE, "--policy", "admlp", "--admlp-train-seed", "101",
                        "--out", str(tmp_path / "c")]) == 2
    assert "must differ" in capsys.readouterr().err


def test_an_occvla_checkpoint_drives_on_rendered_cameras(tiny_checkpoint):
    policy = OccVLADrivePolicy.load(tiny_checkpoint)
    route = dataclasses.replace(route_of_scene(101, 0, 12), time_limit_s=1.5)
    result = run_route(route, lambda start: policy, record_video=True)
    assert result.policy.startswith("occvla:") and result.timing.steps >= 1
    assert result.end != RouteEnd.POLICY_FAILURE, result.end_detail
    frame = result.video[0]
    assert frame.front_camera.shape == (112, 112, 3) and frame.text is not None
    assert frame.meta_action is not None and np.isfinite(frame.plan_xy).all()
    assert result.timing.render_s > 0 and result.timing.policy_s > 0
