"""The nuScenes devkit loads a synthetic dataroot and its records are self-consistent."""

import json

import numpy as np
from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion

from occvla.constants import CAMERA_NAMES
from occvla.sim.synth import NUSCENES_VERSION

# Real nuScenes names (nuScenes v1.0 category.json / attribute.json).
NUSCENES_CATEGORIES = {
    "vehicle.car", "vehicle.truck", "vehicle.bus.rigid", "vehicle.bus.bendy", "vehicle.motorcycle", "vehicle.bicycle",
    "vehicle.trailer", "vehicle.construction", "human.pedestrian.adult", "human.pedestrian.child",
    "movable_object.barrier", "movable_object.trafficcone", "animal",
}
NUSCENES_ATTRIBUTES = {
    "vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving", "pedestrian.standing",
    "pedestrian.sitting_lying_down", "cycle.with_rider", "cycle.without_rider",
}


def test_devkit_loads_synthetic_dataroot(world):
    nusc = NuScenes(version=NUSCENES_VERSION, dataroot=str(world / "nuscenes"), verbose=False)
    meta = json.loads((world / "synth_meta.json").read_text())
    assert len(nusc.scene) == meta["counts"]["scenes"] == 2
    assert len(nusc.sample) == meta["counts"]["frames"] == 16
    assert {c["name"] for c in nusc.category} <= NUSCENES_CATEGORIES
    assert {a["name"] for a in nusc.attribute} <= NUSCENES_ATTRIBUTES
    for scene in nusc.scene:
        token, n = scene["first_sample_token"], 0
        while token:
            sample = nusc.get("sample", token)
            assert set(sample["data"]) == {*CAMERA_NAMES, "LIDAR_TOP"}
            for _channel, sd_token in sample["data"].items():
                path = nusc.get_sample_data_path(sd_token)
                assert (world / "nuscenes" / nusc.get("sample_data", sd_token)["filename"]).is_file(), path
            token, n = sample["next"], n + 1
        assert n == scene["nbr_samples"]
    # the devkit's own geometry: boxes into the camera frame, intrinsics of the image size
    sample = nusc.sample[5]
    _, boxes, k = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert k.shape == (3, 3) and k[0, 2] == 16.0
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    points = np.fromfile(world / "nuscenes" / lidar["filename"], dtype=np.float32).reshape(-1, 5)
    assert len(points) > 100 and np.all(np.isfinite(points))


def test_annotations_link_per_instance_and_sit_in_the_global_frame(world):
    nusc = NuScenes(version=NUSCENES_VERSION, dataroot=str(world / "nuscenes"), verbose=False)
    for inst in nusc.instance:
        chain, token = [], inst["first_annotation_token"]
        while token:
            ann = nusc.get("sample_annotation", token)
            assert ann["instance_token"] == inst["token"]
            chain.append(ann)
            token = ann["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        for a, b in zip(chain[:-1], chain[1:], strict=False):
            assert b["prev"] == a["token"]
            assert nusc.get("sample", b["sample_token"])["timestamp"] > nusc.get("sample", a["sample_token"])["timestamp"]
    moving = [a for a in nusc.sample_annotation
              if a["attribute_tokens"] and nusc.get("attribute", a["attribute_tokens"][0])["name"] == "vehicle.moving"]
    assert moving, "a world without moving vehicles"
    speeds = [np.linalg.norm(nusc.box_velocity(a["token"])[:2]) for a in moving[:20]]
    assert np.nanmax(speeds) > 1.0
    for ann in nusc.sample_annotation[:50]:
        w, length, h = ann["size"]
        assert w > 0 and length > 0 and h > 0
        assert abs(Quaternion(ann["rotation"]).norm - 1) < 1e-6
        # boxes live within the annotation range of their frame's ego pose (global frame)
        sd = nusc.get("sample_data", nusc.get("sample", ann["sample_token"])["data"]["LIDAR_TOP"])
        ego = nusc.get("ego_pose", sd["ego_pose_token"])
        assert np.max(np.abs(np.subtract(ann["translation"][:2], ego["translation"][:2]))) < 75.0
    assert any(a["num_lidar_pts"] > 0 for a in nusc.sample_annotation)
    assert {a["visibility_token"] for a in nusc.sample_annotation} <= {v["token"] for v in nusc.visibility}
