"""`occvla drive --rerun`: a short expert route through the CLI, the recording read back with rerun's own
reader (rerun.chunk.RrdReader): the entity tree, one logged step per driven step on the route's time
line, the ego poses against the route's trace, the scores against the route's JSON; bad combinations
and a missing extra refused before anything is driven."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from occvla.cli import main as occvla_main
from occvla.drive import drive_rerun
from occvla.viz import rerun_layers as layers

from ..support.rerun_readback import read_blueprint, read_recording

ROUTE = ["--world-seed", "101", "--routes", "1", "--route-frames", "12", "--policy", "expert"]
ROUTE_ID = "w101-s0000"


@pytest.fixture(scope="module")
def driven(tmp_path_factory):
    root = tmp_path_factory.mktemp("rerun_drive")
    rrd = root / "route.rrd"
    assert occvla_main(["drive", *ROUTE, "--out", str(root / "drive"), "--rerun", str(rrd)]) == 0
    record = json.loads((root / "drive" / "routes" / f"{ROUTE_ID}.json").read_text())
    return record, read_recording(rrd), rrd


def test_the_recording_holds_every_driven_step_of_the_route_on_its_time_line(driven):
    record, got, rrd = driven
    steps = record["timing"]["steps"]
    assert steps > 1 and record["end"] == "completed"
    expected = {"/" + p for p in (layers.EGO, f"{layers.EGO}/CAM_FRONT", f"{layers.TRAJECTORY}/planned",
                                  drive_rerun.DRIVEN, drive_rerun.AGENTS, drive_rerun.DRIVABLE_AREA,
                                  drive_rerun.LANE_LINES, drive_rerun.GOAL, "text/meta_action", "text/route",
                                  "metrics/ego_speed_mps", "metrics/route_completion_pct", "metrics/driving_score")}
    assert expected <= set(got), expected - set(got)
    ego = got["/" + layers.EGO]
    assert len(ego["Transform3D:translation"]) == steps
    assert ego[drive_rerun.STEP_TIMELINE] == list(range(steps))
    # the route's own time line, in route seconds
    np.testing.assert_allclose([t.total_seconds() for t in ego[ROUTE_ID]], 0.5 * np.arange(steps))
    assert len(got[f"/{layers.TRAJECTORY}/planned"]["LineStrips3D:strips"]) == steps
    assert len(got["/" + drive_rerun.AGENTS]["Boxes3D:centers"]) == steps
    assert len(got[f"/{layers.EGO}/CAM_FRONT"]["EncodedImage:blob"]) == steps  # JPEG-compressed pixels
    # the front camera on the renderer's calibrated pinhole
    pinhole = np.asarray(got[f"/{layers.EGO}/CAM_FRONT"]["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
    np.testing.assert_allclose(pinhole, drive_rerun.front_camera_info(112, 112).intrinsic_33)
    # the expert has no meta action (cleared each step) and says its reason; the route's scores at the end
    assert got["/text/meta_action"]["Clear:is_recursive"] == [[False]] * steps
    reasons = [t[0] for t in got["/text/chain_of_thought"]["TextDocument:text"]]
    assert len(reasons) == steps and all(r == "free road" or " m" in r for r in reasons)
    summary = json.loads(got["/text/route"]["TextDocument:text"][-1][0])
    assert summary["end"] == "completed" and summary["scores"]["driving_score"] == record["scores"]["driving_score"]
    scores = [v[0] for v in got["/metrics/driving_score"]["Scalars:scalars"]]
    assert scores[-1] == pytest.approx(record["scores"]["driving_score"]) and len(scores) == steps + 1
    completion = [v[0] for v in got["/metrics/route_completion_pct"]["Scalars:scalars"]]
    assert completion == sorted(completion) and completion[0] < completion[-1] == 100.0
    assert rrd.stat().st_size > 0
    # the file's layout: the 3D world (Rerun's eye), the front camera, the texts, the infractions' log, the metrics
    layout = read_blueprint(rrd)
    assert {n: (v["class"], v["origin"]) for n, v in layout.items() if n != "panels"} == {
        "world": ("3D", "world"), "CAM_FRONT": ("2D", f"{layers.EGO}/CAM_FRONT"),
        "meta_action": ("TextDocument", "text/meta_action"), "chain_of_thought": ("TextDocument", "text/chain_of_thought"),
        "route": ("TextDocument", "text/route"), "infractions": ("TextLog", drive_rerun.INFRACTIONS),
        "metrics": ("TimeSeries", "metrics")}


def test_the_ego_pose_follows_the_driven_trace_and_the_plan_starts_at_the_ego(driven):
    _, got, _ = driven
    translations = np.asarray(got["/" + layers.EGO]["Transform3D:translation"], dtype=np.float64)[:, 0]
    trace = np.asarray(got["/" + drive_rerun.DRIVEN]["LineStrips3D:strips"][-1][0], dtype=np.float64)
    np.testing.assert_allclose(translations[:, :2], trace[:, :2], atol=1e-4)  # the trace is the poses so far
    assert np.all(translations[:, 2] == 0.0)
    for strips in got[f"/{layers.TRAJECTORY}/planned"]["LineStrips3D:strips"]:
        plan = np.asarray(strips[0])
        assert plan.shape == (7, 3) and np.all(plan[0, :2] == 0.0) and plan[-1, 0] >= 0.0  # ego frame, forward


def test_rerun_with_resume_and_without_the_extra_are_refused_before_any_route_is_driven(tmp_path, capsys,
                                                                                         monkeypatch):
    out = tmp_path / "drive"
    assert occvla_main(["drive", *ROUTE, "--out", str(out), "--resume", "--rerun", str(tmp_path / "a.rrd")]) == 2
    assert "--resume" in capsys.readouterr().err and not out.exists()
    assert occvla_main(["drive", *ROUTE, "--out", str(out), "--rerun", str(tmp_path / "a.txt")]) == 2
    assert "must end in .rrd" in capsys.readouterr().err and not out.exists()
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    assert occvla_main(["drive", *ROUTE, "--out", str(out), "--rerun", str(tmp_path / "a.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'occvla[rerun]'" in err
    assert not out.exists() and not (tmp_path / "a.rrd").exists()


def test_a_model_policy_s_route_records_its_meta_action_and_chain_of_thought_each_step(tiny_checkpoint, tmp_path):
    from occvla.drive.closed_loop import run_route
    from occvla.drive.drive_policies import OccVLADrivePolicy
    from occvla.drive.live_world import start_route_world
    from occvla.drive.routes import SCENE_FRAMES, route_of_scene

    policy = OccVLADrivePolicy.load(tiny_checkpoint)
    route = dataclasses.replace(route_of_scene(101, 0, 12), time_limit_s=1.5)
    result = run_route(route, lambda start: policy, record_video=True)
    layout = start_route_world(route.world_seed, route.scene_index, SCENE_FRAMES).world.layout
    with drive_rerun.route_recording(tmp_path / "model.rrd", "model route") as record:
        record(result, layout)
    got = read_recording(tmp_path / "model.rrd")
    assert len(result.video) >= 1
    assert [t[0] for t in got["/text/meta_action"]["TextDocument:text"]] == [f.meta_action for f in result.video]
    assert [t[0] for t in got["/text/chain_of_thought"]["TextDocument:text"]] == [f.text for f in result.video]
    for frame, strips in zip(result.video, got[f"/{layers.TRAJECTORY}/planned"]["LineStrips3D:strips"], strict=True):
        plan = np.asarray(strips[0], dtype=np.float64)  # back in the world frame: the frame's global plan
        c, s = np.cos(frame.pose[2]), np.sin(frame.pose[2])
        world_xy = frame.pose[:2] + plan[1:, :2] @ np.array([[c, s], [-s, c]])
        np.testing.assert_allclose(world_xy, frame.plan_xy, atol=1e-3)
