"""Throughput of the evaluation metrics on this machine (prints numbers; not a test).

    python benchmarks/bench_metrics.py [--threads N]

Occupancy: `OccupancyMetric.update` on full Occ3D grids (200 x 200 x 16) with a ~70 % camera mask.
Collision: `CollisionMetric.update` (planned + recorded trajectory, oriented-box tests) with N
agents per step. Planning L2 and meta-action accuracy are negligible beside these two.
"""

from __future__ import annotations

import argparse
import time

import torch

from occvla.constants import FUTURE_STEPS, NUM_OCC_CLASSES, OCC_GRID_SHAPE
from occvla.metrics import CollisionMetric, OccupancyMetric

OCC_BATCH = 2
OCC_REPEATS = 10
COLLISION_BATCH = 32
COLLISION_AGENTS = 50
COLLISION_REPEATS = 20


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)

    gt = torch.randint(0, NUM_OCC_CLASSES, (OCC_BATCH, *OCC_GRID_SHAPE), generator=g)
    pred = torch.randint(0, NUM_OCC_CLASSES, (OCC_BATCH, *OCC_GRID_SHAPE), generator=g)
    mask = torch.rand(OCC_BATCH, *OCC_GRID_SHAPE, generator=g) > 0.3
    occ = OccupancyMetric()
    s = _time(lambda: occ.update(pred, gt, mask), OCC_REPEATS)
    print(
        f"occupancy update: {s * 1e3:.1f} ms per batch of {OCC_BATCH} full grids -> {OCC_BATCH / s:.0f} frames/s"
    )
    s = _time(occ.compute, OCC_REPEATS)
    print(f"occupancy compute: {s * 1e3:.2f} ms")

    steps = torch.arange(1, FUTURE_STEPS + 1, dtype=torch.float32)[None, :, None]
    traj = torch.cat(
        [(steps * 2.0).expand(COLLISION_BATCH, -1, -1), torch.zeros(COLLISION_BATCH, FUTURE_STEPS, 1)], -1
    )
    planned = traj + torch.randn(COLLISION_BATCH, FUTURE_STEPS, 2, generator=g)
    valid = torch.ones(COLLISION_BATCH, FUTURE_STEPS, dtype=torch.bool)
    xy = torch.rand(COLLISION_BATCH, FUTURE_STEPS, COLLISION_AGENTS, 2, generator=g) * 80.0 - 40.0
    lwy = torch.tensor([4.5, 1.9, 0.3]).expand(COLLISION_BATCH, FUTURE_STEPS, COLLISION_AGENTS, 3)
    boxes = torch.cat([xy, lwy], dim=-1)
    agent_valid = torch.ones(COLLISION_BATCH, FUTURE_STEPS, COLLISION_AGENTS, dtype=torch.bool)
    col = CollisionMetric()
    s = _time(lambda: col.update(planned, traj, valid, boxes, agent_valid), COLLISION_REPEATS)
    print(
        f"collision update: {s * 1e3:.1f} ms per batch of {COLLISION_BATCH} frames x {COLLISION_AGENTS} agents "
        f"-> {COLLISION_BATCH / s:.0f} frames/s"
    )


if __name__ == "__main__":
    main()
