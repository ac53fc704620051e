"""`occvla viz --rerun`: a recording of a synthetic frame or scene, read back with rerun's own reader and
checked against the record (calibrated cameras), the Occ3D label (voxel counts), the LIDAR_TOP sweep and
the nuScenes ego pose; written atomically; refused in one line without the rerun extra."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from occvla.cli import main as occvla_main
from occvla.constants import CAMERA_NAMES, OCC_FREE_CLASS
from occvla.data.occ3d import load_occ3d_label
from occvla.data.records import read_index, read_record
from occvla.viz import rerun_layers as layers
from occvla.viz.rerun_recording import rerun_recording

from ..support.rerun_readback import mat3x3, read_blueprint, read_recording


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> Path:
    """A micro synthetic world of one scene of 3 key frames, prepared (train split)."""
    from occvla.data.prepare import PrepareSources, prepare_split

    root = tmp_path_factory.mktemp("rerun_viz")
    assert occvla_main(["synth", "--out", str(root / "world"), "--scenes", "1", "--frames-per-scene", "3",
                        "--image-size", "48", "--val-fraction", "0", "--seed", "1", "--workers", "1",
                        "--no-progress"]) == 0
    prepare_split(PrepareSources.synthetic(root / "world"), "train", root / "prep")
    return root / "prep"


def _ego_pose_rows(index) -> dict:
    tables = Path(index.nuscenes_dataroot) / index.nuscenes_version
    return {p["token"]: p for p in json.loads((tables / "ego_pose.json").read_text())}


def test_a_frame_recording_holds_the_calibrated_cameras_the_label_voxels_the_lidar_and_the_ego_pose(prepared, tmp_path):
    index = read_index(prepared)
    record = read_record(prepared, index.entries[1].sample_token)
    path = tmp_path / "frame.rrd"
    assert occvla_main(["viz", "--split", str(prepared), "--frame", "1", "--rerun", str(path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.rrd"]  # no temporary left beside it
    got = read_recording(path)

    expected = {"/world", "/world/ego_vehicle", "/world/ego_vehicle/LIDAR_TOP", "/world/ego_vehicle/annotations",
                "/" + layers.OCC_GT_IN_MASK, "/" + layers.OCC_GT_OUTSIDE_MASK, "/" + layers.OCC_PREDICTED,
                *(f"/world/ego_vehicle/{name}" for name in CAMERA_NAMES),
                *(f"/world/ego_vehicle/trajectory/{name}" for name in ("past", "future_true", "planned")),
                "/text/meta_action", "/text/chain_of_thought_target", "/metrics/ego_speed_mps"}
    assert expected <= set(got)
    for camera in record.cameras:
        entity = got[f"/world/ego_vehicle/{camera.name}"]
        np.testing.assert_allclose(mat3x3(entity["Pinhole:image_from_camera"][0][0]), camera.intrinsic_33, rtol=1e-6)
        assert entity["Pinhole:resolution"][0] == [[camera.width, camera.height]]
        pose = np.asarray(camera.sensor_to_ego_44)
        np.testing.assert_allclose(entity["Transform3D:translation"][0][0], pose[:3, 3], rtol=1e-6)
        np.testing.assert_allclose(mat3x3(entity["Transform3D:mat3x3"][0][0]), pose[:3, :3], atol=1e-6)
        image = Path(index.nuscenes_dataroot) / camera.path
        assert bytes(entity["EncodedImage:blob"][0][0]) == image.read_bytes()

    label = load_occ3d_label(Path(index.occ3d_root) / record.occ_path)
    occupied = label.semantics_XYZ != OCC_FREE_CLASS
    in_mask = got["/" + layers.OCC_GT_IN_MASK]
    outside = got["/" + layers.OCC_GT_OUTSIDE_MASK]
    assert len(in_mask["Boxes3D:centers"][0]) == int((occupied & label.mask_camera_XYZ).sum()) > 0
    assert len(outside["Boxes3D:centers"][0]) == int((occupied & ~label.mask_camera_XYZ).sum()) > 0
    assert sorted(set(in_mask["Boxes3D:class_ids"][0])) == sorted(set(label.semantics_XYZ[occupied & label.mask_camera_XYZ].tolist()))
    assert got["/" + layers.OCC_PREDICTED]["Clear:is_recursive"] == [[False]]  # no prediction: the layer is empty
    # no class name drawn on each voxel: thousands of label plates hid the 3D view
    assert in_mask["Boxes3D:show_labels"] == outside["Boxes3D:show_labels"] == [[False]]

    sample_data = json.loads((Path(index.nuscenes_dataroot) / index.nuscenes_version / "sample_data.json").read_text())
    lidar = next(r for r in sample_data if r["sample_token"] == record.sample_token and "LIDAR_TOP" in r["filename"]
                 and r["is_key_frame"])
    sweep = np.fromfile(Path(index.nuscenes_dataroot) / lidar["filename"], dtype=np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(got["/world/ego_vehicle/LIDAR_TOP"]["Points3D:positions"][0], sweep[:, :3])
    ego_pose = _ego_pose_rows(index)[lidar["ego_pose_token"]]
    np.testing.assert_allclose(got["/world/ego_vehicle"]["Transform3D:translation"][0][0], ego_pose["translation"])
    w, x, y, z = ego_pose["rotation"]
    np.testing.assert_allclose(got["/world/ego_vehicle"]["Transform3D:quaternion"][0][0], [x, y, z, w], atol=1e-7)

    assert len(got["/world/ego_vehicle/annotations"]["Boxes3D:labels"][0]) == len(record.objects)
    stamps = got["/world/ego_vehicle"][record.scene_name]  # the scene's own time line, the record's timestamp
    assert [int(np.datetime64(t, "us").astype(np.int64)) for t in stamps] == [record.timestamp_us]
    assert got["/text/meta_action"]["TextDocument:text"][0][0].startswith("true: ")

    # The file opens on its own layout: the 3D world from behind and above the ego (20 m or more behind
    # it along its heading, above it, looking at a point ahead), the six cameras, the texts, the metrics.
    layout = read_blueprint(path)
    world = layout["world"]
    assert (world["class"], world["origin"]) == ("3D", "world")
    assert world["contents"] == ["+ $origin/**", f"- {layers.OCC_GT_OUTSIDE_MASK}"]
    ego_xyz = np.asarray(ego_pose["translation"])
    heading = np.array([1 - 2 * (y * y + z * z), 2 * (w * z + x * y), 0.0])  # the ego's x axis in the world
    eye, target = np.asarray(world["eye"]["position"]) - ego_xyz, np.asarray(world["eye"]["look_target"]) - ego_xyz
    assert eye @ heading < -20 and eye[2] > 10 and target @ heading > 0
    for camera in record.cameras:
        assert (layout[camera.name]["class"], layout[camera.name]["origin"]) == ("2D", f"world/ego_vehicle/{camera.name}")
    assert {n: layout[n]["class"] for n in ("meta_action", "chain_of_thought", "metrics")} == {
        "meta_action": "TextDocument", "chain_of_thought": "TextDocument", "metrics": "TimeSeries"}
    assert layout["panels"] == {"blueprint_panel": 2, "selection_panel": 2, "time_panel": 2}  # PanelState.Collapsed


def test_a_scene_recording_logs_every_key_frame_on_the_scene_time_line(prepared, tmp_path):
    index = read_index(prepared)
    scene = index.entries[0].scene_name
    path = tmp_path / "scene.rrd"
    assert occvla_main(["viz", "--split", str(prepared), "--scene", scene, "--rerun", str(path)]) == 0
    got = read_recording(path)
    records = [read_record(prepared, e.sample_token) for e in index.entries if e.scene_name == scene]
    assert len(got["/world/ego_vehicle"][scene]) == len(records) == 3
    assert got["/world/ego_vehicle"]["frame"] == [0, 1, 2]
    for record, counts in zip(records, got["/" + layers.OCC_GT_IN_MASK]["Boxes3D:centers"], strict=True):
        label = load_occ3d_label(Path(index.occ3d_root) / record.occ_path)
        assert len(counts) == int(((label.semantics_XYZ != OCC_FREE_CLASS) & label.mask_camera_XYZ).sum())


def test_a_failed_recording_leaves_no_file(tmp_path):
    path = tmp_path / "broken.rrd"
    with pytest.raises(RuntimeError, match="midway"), rerun_recording(path, "broken") as rec:
        layers.log_static(rec)
        raise RuntimeError("midway")
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_are_refused_before_anything_is_written(prepared, tmp_path, capsys):
    scene = read_index(prepared).entries[0].scene_name
    for argv, message in (
        (["--frame", "0", "--rerun", str(tmp_path / "frame.txt")], "must end in .rrd"),
        (["--scene", scene, "--out", str(tmp_path)], "needs --rerun"),
        (["--scene", "scene-9999", "--rerun", str(tmp_path / "a.rrd")], "not a scene of the split"),
        (["--frame", "0"], "nothing to write"),
    ):
        assert occvla_main(["viz", "--split", str(prepared), *argv]) == 2
        assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_without_the_rerun_extra_the_flag_fails_in_one_line_naming_it(prepared, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    assert occvla_main(["viz", "--split", str(prepared), "--frame", "0", "--rerun", str(tmp_path / "a.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'occvla[rerun]'" in err
    assert list(tmp_path.iterdir()) == []
