"""One scene of `occvla synth`: simulate it, render its cameras and lidar, write its sample files and
Occ3D labels, and return its nuScenes table records, questions and side outputs for the parent to merge
(occvla/sim/synth.py). A scene depends only on the seed, its index and the config, never on the other
scenes or the worker that builds it.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image

from occvla.constants import CAMERA_NAMES
from occvla.sim import can_bus, hd_map
from occvla.sim import capture_timeline as ct
from occvla.sim import nuscenes_tables as nt
from occvla.sim.drawn_boxes import frame_drawing
from occvla.sim.occupancy import global_to_ego_xy, object_voxels, occ3d_labels, voxelise
from occvla.sim.omnidrive import frame_files as omnidrive_files
from occvla.sim.qa import STATUS_BY_ATTRIBUTE, QAObject, generate_questions, question_text
from occvla.sim.rig import LIDAR_NAME, yaw_quaternion
from occvla.sim.scenario import SceneSim, frame_boxes, simulate_scene
from occvla.sim.sensors import SensorModel
from occvla.sim.synth_config import SynthConfig
from occvla.sim.world import GROUND_TOP_Z

JPEG_QUALITY = 90
ANNOTATION_RANGE_M = 50.0  # nuScenes annotates objects around the ego within about this range
ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: npz bytes depend only on content
NPZ_COMPRESS_LEVEL = 6  # zlib default: ~22 KB a frame (level 1: ~52 KB, level 3: ~37 KB)


def scene_name(index: int) -> str:
    return f"scene-{index:04d}"


# --- writers -------------------------------------------------------------------------------------
def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A compressed .npz whose bytes depend only on the arrays (numpy's writer stamps the time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=NPZ_COMPRESS_LEVEL) as zf:
        for key, arr in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info._compresslevel = NPZ_COMPRESS_LEVEL  # ZipFile.writestr(ZipInfo) ignores the archive's level
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    path.write_bytes(buf.getvalue())


def _jpeg_bytes(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


_r = nt.table_float


# --- one scene -----------------------------------------------------------------------------------
_SENSORS: dict[tuple[int, int], SensorModel] = {}


def sensors_for(image_wh: tuple[int, int]) -> SensorModel:
    """The sensor model of one image size, built once per process (the parent builds it before forking)."""
    if image_wh not in _SENSORS:
        _SENSORS[image_wh] = SensorModel(*image_wh)
    return _SENSORS[image_wh]


def _channel_formats(sensors: SensorModel) -> dict[str, ct.ChannelFormat]:
    formats = {cam.name: ct.ChannelFormat("jpg", "jpg", cam.width, cam.height) for cam in sensors.rig}
    formats[LIDAR_NAME] = ct.ChannelFormat("pcd", "pcd.bin", 0, 0)
    return formats


def _qa_answer(template_type: str, answer: str) -> str | int:
    """NuScenes-QA writes count answers as JSON numbers (its loader and evaluator str() them)."""
    return int(answer) if template_type == "count" else answer


def build_scene(cfg: SynthConfig, index: int, root: Path, split: str) -> dict:
    """Simulate, render and write one scene; returns its table records and side outputs."""
    seed = cfg.seed
    sensors = sensors_for(cfg.image_wh)
    sim = simulate_scene(seed, index, cfg.frames_per_scene, cfg.world_version)
    name = scene_name(index)
    tok = lambda *p: nt.make_token(seed, name, *p)  # noqa: E731
    scene_token, log_token = tok("scene"), tok("log")
    sample_tokens = [tok("sample", f) for f in range(sim.num_frames)]
    rec: dict[str, list] = {k: [] for k in ("ego_pose", "sample", "sample_data", "sample_annotation", "instance")}
    origin = nt.scene_origin(index)  # the scene's place in the shared map: every written global pose is shifted
    global_poses = [(x + origin[0], y + origin[1], yaw) for x, y, yaw in sim.ego_poses]
    captures = ct.scene_capture_records(seed, tok, index, name, global_poses, sample_tokens, _channel_formats(sensors))
    for c in captures:
        rec["sample_data"].append(c.sample_data)
        rec["ego_pose"].append(c.ego_pose)
    key = {(c.capture.channel, c.capture.frame): c for c in captures if c.capture.is_key_frame}
    nbytes_can = _write_can_bus(root / "nuscenes" / can_bus.CAN_BUS_DIR, sim, name, origin)
    truth, questions, occ_infos, omnidrive = [], [], {}, {}
    ann_chain: dict[int, list[str]] = {}
    nbytes = 0
    for f in range(sim.num_frames):
        ts = nt.frame_timestamp(index, f)
        rec["sample"].append({"token": sample_tokens[f], "timestamp": ts,
                              "prev": sample_tokens[f - 1] if f > 0 else "",
                              "next": sample_tokens[f + 1] if f + 1 < sim.num_frames else "", "scene_token": scene_token})
        semantics, instance = voxelise(sim.layout, sim.ego_poses[f], frame_boxes(sim, f))
        objects = object_voxels(instance)
        obs = sensors.observe(semantics, sim.layout, sim.ego_poses[f], objects, instance, frame_drawing(sim, f))
        label = occ3d_labels(semantics, objects)
        for c, cam in enumerate(sensors.rig):
            data = _jpeg_bytes(obs.images[c])
            (root / "nuscenes" / key[(cam.name, f)].sample_data["filename"]).write_bytes(data)
            nbytes += len(data)
        data = obs.lidar_points_N5.astype(np.float32).tobytes()
        (root / "nuscenes" / key[(LIDAR_NAME, f)].sample_data["filename"]).write_bytes(data)
        nbytes += len(data)
        gt_dir = root / "occ3d" / "gts" / name / sample_tokens[f]
        gt_dir.mkdir(parents=True)
        write_npz(gt_dir / "labels.npz", {"semantics": label, "mask_lidar": obs.mask_lidar, "mask_camera": obs.mask_camera})
        nbytes += (gt_dir / "labels.npz").stat().st_size
        occ_infos[sample_tokens[f]] = _occ3d_frame_info(sensors, key, f, name, sample_tokens)
        objects = _annotate(seed, tok, sim, f, sample_tokens[f], instance, obs, rec, ann_chain, origin)
        qrng = np.random.default_rng([seed, index, f, 0x0A])
        for spec, ans in generate_questions(qrng, objects):
            questions.append({"split": split, "sample_token": sample_tokens[f], "question": question_text(spec),
                              "answer": _qa_answer(spec.template_type, ans), "num_hop": spec.num_hop,
                              "template_type": spec.template_type})
        intent = sim.intents[f]
        omnidrive[sample_tokens[f]] = omnidrive_files(objects, intent, sim.ego_speeds[f])
        truth.append({"sample_token": sample_tokens[f], "scene_name": name, "frame_index": f,
                      "velocity_intent": intent.velocity.text, "direction_intent": intent.direction.text,
                      "features": {k: _r(v) for k, v in sim.features[f].items()}})
    _link_annotations(rec, ann_chain)
    for agent_id, chain in ann_chain.items():
        rec["instance"].append({"token": tok("instance", agent_id),
                                "category_token": nt.category_token(seed, sim.agents[agent_id].cls.category),
                                "nbr_annotations": len(chain), "first_annotation_token": chain[0],
                                "last_annotation_token": chain[-1]})
    scene = {"token": scene_token, "log_token": log_token, "nbr_samples": sim.num_frames,
             "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1], "name": name,
             "description": _describe(sim)}
    log = {"token": log_token, "logfile": f"{name}-log", "vehicle": "synth-ego", "date_captured": "2020-09-13",
           "location": nt.LOCATION}
    lanes = [_round_lane(lane, origin) for lane in sim.layout.lanes()]
    return {"index": index, "name": name, "records": rec, "scene": scene, "log": log, "truth": truth,
            "questions": questions, "occ_infos": occ_infos, "omnidrive": omnidrive, "lanes": lanes,
            "map": hd_map.scene_map(seed, name, sim.layout, origin), "bytes": nbytes,
            "frames": sim.num_frames, "can_bus_bytes": nbytes_can}


def _write_can_bus(folder: Path, sim: SceneSim, name: str, origin: tuple[float, float]) -> int:
    """The scene's CAN bus expansion files (sim/can_bus.py); returns their bytes."""
    if sim.ego_track is None:
        return 0
    nbytes = 0
    for message, rows in ((can_bus.POSE_MESSAGE, can_bus.pose_messages(sim.scene_index, sim.ego_track, origin)),
                          (can_bus.VEHICLE_MONITOR_MESSAGE, can_bus.vehicle_monitor_messages(sim.scene_index,
                                                                                             sim.ego_track))):
        data = (json.dumps(rows, separators=(",", ":")) + "\n").encode()
        (folder / can_bus.message_filename(name, message)).write_bytes(data)
        nbytes += len(data)
    return nbytes


def _occ3d_frame_info(sensors: SensorModel, key: dict, f: int, name: str, sample_tokens: list[str]) -> dict:
    """One frame of Occ3D's annotations.json scene_infos (its README's fields; "timestamp" is a string
    there, the ego poses are the key-frame sample_data's)."""
    def pose(c: ct.CaptureRecords) -> dict:
        return {k: c.ego_pose[k] for k in ("translation", "rotation", "timestamp")}

    lidar = key[(LIDAR_NAME, f)]
    cameras = {}
    for cam in sensors.rig:
        c, calib = key[(cam.name, f)], nt.camera_calibration(cam)
        cameras[cam.name] = {"img_path": c.sample_data["filename"], "intrinsic": calib["camera_intrinsic"],
                             "extrinsic": {"translation": calib["translation"], "rotation": calib["rotation"]},
                             "ego_pose": pose(c)}
    assert tuple(cameras) == CAMERA_NAMES
    return {"timestamp": str(lidar.capture.timestamp_us), "camera_sensor": cameras,
            "ego_pose": {k: lidar.ego_pose[k] for k in ("translation", "rotation")},
            "gt_path": f"gts/{name}/{sample_tokens[f]}/labels.npz",
            "prev": sample_tokens[f - 1] if f > 0 else "",
            "next": sample_tokens[f + 1] if f + 1 < len(sample_tokens) else ""}


def _annotate(seed, tok, sim: SceneSim, f, sample_token, instance, obs, rec, ann_chain, origin) -> list[QAObject]:
    """sample_annotation records of the agents near the ego; returns the frame's QA scene graph.
    An agent's visibility token bins its visible fraction in the cameras with only other things
    occluding (visibility.py: nuScenes' definition; a car seen end-on is fully visible)."""
    pose = sim.ego_poses[f]
    num_ids = len(sim.agents) + 1  # agent i owns instance id i + 1
    lidar_counts = np.bincount(instance.ravel()[obs.lidar_hit_voxels], minlength=num_ids)
    visibility = np.zeros(num_ids)
    visibility[: len(obs.object_visibility)] = obs.object_visibility
    objects = []
    for i, a in enumerate(sim.agents):
        x, y, yaw, _ = a.history[f]
        lx, ly = global_to_ego_xy(pose, x, y)
        if abs(float(lx)) > ANNOTATION_RANGE_M or abs(float(ly)) > ANNOTATION_RANGE_M:
            continue
        attr = a.attribute(speed=a.history[f][3])
        w, length, h = a.cls.size_wlh
        token = tok("sample_annotation", i, f)
        n_pts = int(lidar_counts[i + 1])
        rec["sample_annotation"].append({
            "token": token, "sample_token": sample_token, "instance_token": tok("instance", i),
            "visibility_token": nt.visibility_token(float(visibility[i + 1])),
            "attribute_tokens": [nt.attribute_token(seed, attr)] if attr else [],
            "translation": [_r(x + origin[0]), _r(y + origin[1]), _r(GROUND_TOP_Z + h / 2)], "size": [w, length, h],
            "rotation": [_r(v) for v in yaw_quaternion(yaw)], "prev": "", "next": "",
            "num_lidar_pts": n_pts, "num_radar_pts": 0})
        ann_chain.setdefault(i, []).append(token)
        if n_pts > 0:
            objects.append(QAObject(a.cls.qa_name, STATUS_BY_ATTRIBUTE.get(attr), float(lx), float(ly)))
    return objects


def _link_annotations(rec: dict, chains: dict[int, list[str]]) -> None:
    by_token = {r["token"]: r for r in rec["sample_annotation"]}
    for chain in chains.values():
        for prev, nxt in zip(chain[:-1], chain[1:], strict=False):
            by_token[prev]["next"] = nxt
            by_token[nxt]["prev"] = prev


def _describe(sim: SceneSim) -> str:
    lay = sim.layout
    parts = [f"{lay.n_forward}+{lay.n_backward} lanes"]
    if lay.intersection_x is not None:
        parts.append("4-way intersection")
    return ", ".join(parts)


def _round_lane(lane: dict, origin: tuple[float, float]) -> dict:
    out = dict(lane)
    out["centerline_xy"] = [[_r(x + origin[0]), _r(y + origin[1])] for x, y in lane["centerline_xy"]]
    return out
