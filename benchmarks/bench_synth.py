"""Synthetic-world throughput: frames per second (6 views, masks, lidar, QA and every file
included) and bytes per frame on disk. Not a test; prints its numbers.

    .venv/bin/python benchmarks/bench_synth.py [--scenes 4] [--frames 40] [--workers 2] [--image-size 112] [--world-version 1|2]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from occvla.sim.drawn_boxes import frame_drawing
from occvla.sim.occupancy import voxelise
from occvla.sim.scenario import frame_boxes, simulate_scene
from occvla.sim.sensors import SensorModel
from occvla.sim.synth import SynthConfig, synthesize


def per_stage(image_size: int, frames: int = 10, world_version: int = 1) -> None:
    """Single-process CPU time per frame of each stage (after the one-off precompute); CPU time,
    not wall time, because the machine is shared."""
    t0 = time.process_time()
    sensors = SensorModel(image_size)
    print(f"  precompute (ray paths + voxel projections, once per process): {time.process_time() - t0:.2f} s")
    sim = simulate_scene(0, 0, frames, world_version)
    vox = obs = 0.0
    for f in range(frames):
        t = time.process_time()
        sem, _ = voxelise(sim.layout, sim.ego_poses[f], frame_boxes(sim, f))
        t1 = time.process_time()
        sensors.observe(sem, sim.layout, sim.ego_poses[f], drawing=frame_drawing(sim, f))
        t2 = time.process_time()
        vox, obs = vox + t1 - t, obs + t2 - t1
    t = time.process_time()
    hits = sensors.cam_paths.cast(__import__("occvla.sim.raycast", fromlist=["x"]).flat_with_sentinel(sem))
    cast_ms = (time.process_time() - t) * 1e3
    print(f"  voxelise {vox / frames * 1e3:.1f} ms | render 6 views + camera/lidar masks + lidar {obs / frames * 1e3:.1f} ms"
          f" (of which the 6-view ray cast {cast_ms:.1f} ms, {len(hits.voxel_R)} rays)")


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=112)
    ap.add_argument("--world-version", type=int, default=1, choices=(1, 2))
    args = ap.parse_args()
    print(f"per-stage, one process, {args.image_size} px, world version {args.world_version}:")
    per_stage(args.image_size, world_version=args.world_version)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "world"
        cfg = SynthConfig(out=out, scenes=args.scenes, frames_per_scene=args.frames, image_size=args.image_size,
                          workers=args.workers, world_version=args.world_version)
        t = time.perf_counter()
        cpu0 = _cpu_seconds()
        meta = synthesize(cfg, progress=False)
        wall = time.perf_counter() - t
        cpu = _cpu_seconds() - cpu0
        frames = meta["counts"]["frames"]
        sizes: dict[str, int] = defaultdict(int)
        for p in out.rglob("*"):
            if p.is_file():
                kind = ("camera jpg" if p.suffix == ".jpg" else "lidar bin" if p.suffix == ".bin"
                        else "occ3d labels.npz" if p.suffix == ".npz" else "tables / json")
                sizes[kind] += p.stat().st_size
    print(f"end to end: {frames} frames ({args.scenes} scenes x {args.frames}) at {args.image_size} px with "
          f"{args.workers} workers in {wall:.1f} s -> {frames / wall:.1f} frames/s (incl. process start-up and precompute)")
    # The machine is shared: CPU seconds per frame say what 2 uncontended cores would do.
    print(f"  CPU time {cpu:.1f} s ({cpu / frames * 1e3:.0f} ms per frame) -> {args.workers * frames / cpu:.1f} frames/s on "
          f"{args.workers} uncontended cores; load average during the run {os.getloadavg()[0]:.1f}")
    total = sum(sizes.values())
    print(f"bytes per frame: {total / frames / 1e3:.1f} KB total; "
          + ", ".join(f"{k} {v / frames / 1e3:.1f} KB" for k, v in sorted(sizes.items())))


if __name__ == "__main__":
    main()
