"""`occvla synth`: write a synthetic world in the nuScenes / Occ3D / NuScenes-QA formats.

Scenes are simulated and rendered independently (one task per scene, any number of worker
processes; occvla/sim/synth_scene.py); each task writes its scene's files and returns its table
records, which the parent merges in scene order and writes as the nuScenes tables, Occ3D annotations,
NuScenes-QA and OmniDrive files here, so the output never depends on the worker count or scheduling.
The config (`SynthConfig`, occvla/sim/synth_config.py) is importable from here too. Everything
goes into a temporary sibling directory that is renamed into place after `synth_meta.json`, the
completion marker, has been written: an interrupted run leaves no complete-looking DIR.
"""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from occvla.atomic_write import dir_swapped_in, write_file_atomic
from occvla.output_dir import check_replaceable, output_lock, remove_stale_temps, write_marker
from occvla.sim import can_bus, hd_map
from occvla.sim import nuscenes_tables as nt
from occvla.sim.rig import make_rig
from occvla.sim.synth_config import SynthConfig
from occvla.sim.synth_scene import build_scene, scene_name, sensors_for  # noqa: F401 (scene_name: callers import it here)

# 2: the world also writes the nuScenes CAN bus expansion (nuscenes/can_bus/, sim/can_bus.py; meta "can_bus").
# A world of version 1 has none, and prepare reads its ego state from the poses as before.
SYNTH_VERSION = "occvla-synth-2"
NUSCENES_VERSION = "v1.0-synth"
META_FILE = "synth_meta.json"
COMMAND = "synth"  # the name in the output folder's marker and lock (occvla/output_dir.py)
MAP_PNG_SIZE = 64


def val_scene_indices(cfg: SynthConfig) -> set[int]:
    n_val = int(round(cfg.scenes * cfg.val_fraction))
    if cfg.val_fraction > 0 and cfg.scenes >= 2:
        n_val = max(1, min(n_val, cfg.scenes - 1))
    order = np.random.default_rng([cfg.seed, 0x5A17]).permutation(cfg.scenes)
    return {int(i) for i in order[:n_val]}


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=None, separators=(",", ":"), sort_keys=False) + "\n")


# --- orchestration ---------------------------------------------------------------------------------
def _task(args: tuple[SynthConfig, int, str, str]) -> dict:
    cfg, index, root, split = args
    return build_scene(cfg, index, Path(root), split)


def synthesize(cfg: SynthConfig, progress: bool = True) -> dict:
    """Write the world to cfg.out, one writer at a time; returns the meta record. Raises FileExistsError /
    ValueError (OutputError: --out busy, or not a world synth wrote, so --overwrite may not replace it)."""
    out = Path(cfg.out)
    if not out.parent.exists():
        raise ValueError(f"parent directory of --out does not exist: {out.parent}")
    with output_lock(out, COMMAND):
        remove_stale_temps(out)
        if out.exists() and not cfg.overwrite:
            raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
        if out.exists():
            check_replaceable(out, COMMAND)
        return _write_world(cfg, out, progress)


def _write_world(cfg: SynthConfig, out: Path, progress: bool) -> dict:
    # Built in .NAME.partial-PID; the previous world (renamed .NAME.old-PID) stays whole until the new one is in.
    with dir_swapped_in(out, create=False) as tmp:
        meta = _write_all(cfg, tmp, progress)
        write_marker(tmp, COMMAND)
    return meta


def _write_all(cfg: SynthConfig, tmp: Path, progress: bool) -> dict:
    nus = tmp / "nuscenes"
    for ch in nt.CHANNELS:
        (nus / "samples" / ch).mkdir(parents=True)
    (nus / "maps").mkdir()
    (nus / can_bus.CAN_BUS_DIR).mkdir()
    (nus / NUSCENES_VERSION).mkdir()
    (tmp / "occ3d" / "gts").mkdir(parents=True)
    (tmp / "nuscenes_qa").mkdir()
    val = val_scene_indices(cfg)
    tasks = [(cfg, i, str(tmp), "val" if i in val else "train") for i in range(cfg.scenes)]
    results: list[dict] = []
    sensors_for(cfg.image_wh)  # built once here, inherited by the forked workers (copy-on-write)
    bar = tqdm(total=cfg.scenes, desc="synth scenes", unit="scene", disable=not progress)
    if cfg.workers == 1 or cfg.scenes == 1:
        for t in tasks:
            results.append(_task(t))
            bar.update(1)
    else:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(min(cfg.workers, cfg.scenes)) as pool:
            for res in pool.imap_unordered(_task, tasks):
                results.append(res)
                bar.update(1)
    bar.close()
    results.sort(key=lambda r: r["index"])  # merge in scene order: independent of scheduling
    return _write_tables(cfg, tmp, results, val)


def _write_tables(cfg: SynthConfig, tmp: Path, results: list[dict], val: set[int]) -> dict:
    seed = cfg.seed
    rig = make_rig(*cfg.image_wh)
    tables = nt.static_tables(seed, rig, [r["log"]["token"] for r in results])
    for key in ("instance", "ego_pose", "sample", "sample_data", "sample_annotation"):
        tables[key] = [row for r in results for row in r["records"][key]]
    tables["scene"] = [r["scene"] for r in results]
    tables["log"] = [r["log"] for r in results]
    table_dir = tmp / "nuscenes" / NUSCENES_VERSION
    for name in nt.TABLE_NAMES:
        write_json(table_dir / f"{name}.json", tables[name])
    Image.fromarray(np.zeros((MAP_PNG_SIZE, MAP_PNG_SIZE), np.uint8)).save(tmp / "nuscenes" / nt.MAP_FILENAME)
    train_names = [r["name"] for r in results if r["index"] not in val]
    val_names = [r["name"] for r in results if r["index"] in val]
    write_json(tmp / "occ3d" / "annotations.json", {
        "train_split": train_names, "val_split": val_names,
        "scene_infos": {r["name"]: r["occ_infos"] for r in results}})
    for split, names in (("train", train_names), ("val", val_names)):
        qs = [q for r in results if r["name"] in names for q in r["questions"]]
        write_json(tmp / "nuscenes_qa" / f"NuScenes_{split}_questions.json",
                   {"info": {"description": f"synthetic NuScenes-QA ({split})", "version": SYNTH_VERSION,
                             "seed": seed}, "questions": qs})
        # OmniDrive-nuScenes' layout: <kind>/<split>/<sample_token>.json (occvla/data/omnidrive.py).
        for kind in ("desc", "vqa", "conv"):
            folder = tmp / "omnidrive" / kind / split
            folder.mkdir(parents=True)
            for r in results:
                if r["name"] in names:
                    for token, files in r["omnidrive"].items():
                        write_json(folder / f"{token}.json", files[kind])
    with open(tmp / "synth_truth.jsonl", "w") as fh:
        for r in results:
            for row in r["truth"]:
                fh.write(json.dumps(row, separators=(",", ":")) + "\n")
    write_json(tmp / "synth_lanes.json", {r["name"]: r["lanes"] for r in results})
    (tmp / "nuscenes" / nt.MAP_EXPANSION_DIR).mkdir(parents=True)
    write_json(tmp / "nuscenes" / nt.MAP_EXPANSION_DIR / f"{nt.LOCATION}.json",
               hd_map.map_expansion([r["map"] for r in results]))
    frames = sum(r["frames"] for r in results)
    meta = {
        "version": SYNTH_VERSION, "seed": seed, "args": cfg.args_dict(), "nuscenes_version": NUSCENES_VERSION,
        "counts": {"scenes": len(results), "train_scenes": len(train_names), "val_scenes": len(val_names),
                   "frames": frames, "annotations": len(tables["sample_annotation"]),
                   "questions": sum(len(r["questions"]) for r in results)},
        "bytes_per_frame_samples_and_labels": round(sum(r["bytes"] for r in results) / max(frames, 1)),
        "can_bus": {"dir": f"nuscenes/{can_bus.CAN_BUS_DIR}",
                    "messages": [can_bus.POSE_MESSAGE, can_bus.VEHICLE_MONITOR_MESSAGE],
                    "pose_hz": 1_000_000 // can_bus.POSE_PERIOD_US,
                    "scenes": sum(r["can_bus_bytes"] > 0 for r in results),
                    "bytes": sum(r["can_bus_bytes"] for r in results)},
    }
    write_file_atomic(tmp / META_FILE, lambda part: write_json(part, meta), tmp=tmp / (META_FILE + ".tmp"))
    return meta
