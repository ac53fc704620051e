"""One process of the distributed-metrics test: `python dist_metrics_worker.py RANK WORLD INIT_FILE OUT_JSON`.

Every rank builds the same seeded synthetic dataset, updates every metric with its shard
(frames rank, rank + WORLD, ...) and writes what `compute()` returned. Imported by the test too,
which computes the single-process reference with `compute_results(WORLD=1 shard)`.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import torch

from occvla.metrics import (
    QA_TEMPLATE_TYPES,
    CollisionMetric,
    MetaActionAccuracyMetric,
    OccupancyMetric,
    PlanningL2Metric,
    QAAccuracyMetric,
)

NUM_FRAMES = 7
NUM_AGENTS = 5
GRID = (8, 8, 4)
ANSWERS = ("yes", "no", "0", "1", "2", "car", "moving")


def make_data(seed: int = 0) -> dict[str, torch.Tensor | list]:
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(1, 7, dtype=torch.float64)[None, :, None]
    gt = torch.cat(
        [(steps * 2.0).expand(NUM_FRAMES, 6, 1), torch.zeros(NUM_FRAMES, 6, 1, dtype=torch.float64)], dim=-1
    )
    gt = gt + torch.randn(NUM_FRAMES, 6, 2, generator=g, dtype=torch.float64) * 0.2
    pred = gt + torch.randn(NUM_FRAMES, 6, 2, generator=g, dtype=torch.float64)
    valid = torch.ones(NUM_FRAMES, 6, dtype=torch.bool)
    valid[3, 4:] = False
    # Agents scattered around the road so that a fair share of steps collide.
    xy = torch.rand(NUM_FRAMES, 6, NUM_AGENTS, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [14.0, 6.0]
    ) - torch.tensor([0.0, 3.0])
    size = torch.tensor([4.0, 1.8], dtype=torch.float64).expand(NUM_FRAMES, 6, NUM_AGENTS, 2)
    yaw = torch.rand(NUM_FRAMES, 6, NUM_AGENTS, 1, generator=g, dtype=torch.float64) * 3.0
    boxes = torch.cat([xy, size, yaw], dim=-1)
    agent_valid = torch.rand(NUM_FRAMES, 6, NUM_AGENTS, generator=g) > 0.3
    occ_gt = torch.randint(0, 18, (NUM_FRAMES, *GRID), generator=g)
    occ_pred = torch.where(
        torch.rand(NUM_FRAMES, *GRID, generator=g) > 0.5,
        occ_gt,
        torch.randint(0, 18, (NUM_FRAMES, *GRID), generator=g),
    )
    occ_mask = torch.rand(NUM_FRAMES, *GRID, generator=g) > 0.4
    questions_per_frame = 3
    n_q = NUM_FRAMES * questions_per_frame
    qa = {
        "pred": [ANSWERS[int(i)] for i in torch.randint(0, len(ANSWERS), (n_q,), generator=g)],
        "ref": [ANSWERS[int(i)] for i in torch.randint(0, len(ANSWERS), (n_q,), generator=g)],
        "type": [QA_TEMPLATE_TYPES[int(i)] for i in torch.randint(0, 5, (n_q,), generator=g)],
        "hop": [int(i) for i in torch.randint(0, 2, (n_q,), generator=g)],
    }
    meta = [torch.randint(0, n, (NUM_FRAMES,), generator=g) for n in (3, 6, 3, 6)]
    return dict(
        gt=gt,
        pred=pred,
        valid=valid,
        boxes=boxes,
        agent_valid=agent_valid,
        occ_gt=occ_gt,
        occ_pred=occ_pred,
        occ_mask=occ_mask,
        qa=qa,
        qa_per_frame=questions_per_frame,
        meta=meta,
    )


def to_device(data: dict, device: str) -> dict:
    moved = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in data.items()}
    moved["meta"] = [m.to(device) for m in data["meta"]]
    return moved


def compute_results(rank: int, world: int, data: dict | None = None) -> dict:
    d = make_data() if data is None else data
    frames = list(range(rank, NUM_FRAMES, world))
    idx = torch.tensor(frames)
    planning, collision, occupancy = PlanningL2Metric(), CollisionMetric(), OccupancyMetric()
    qa, meta = QAAccuracyMetric(), MetaActionAccuracyMetric()
    for f in frames:  # one frame per update: results must not depend on how updates are batched
        sl = slice(f, f + 1)
        planning.update(d["pred"][sl], d["gt"][sl], d["valid"][sl])
        occupancy.update(d["occ_pred"][sl], d["occ_gt"][sl], d["occ_mask"][sl])
    collision.update(d["pred"][idx], d["gt"][idx], d["valid"][idx], d["boxes"][idx], d["agent_valid"][idx])
    q = [i for f in frames for i in range(f * d["qa_per_frame"], (f + 1) * d["qa_per_frame"])]
    qa.update(*([d["qa"][k][i] for i in q] for k in ("pred", "ref", "type", "hop")))
    meta.update(*(m[idx] for m in d["meta"]))
    local = OccupancyMetric(sync=False)  # a rank-local view: must not reduce, must not block
    for f in frames:
        local.update(d["occ_pred"][f : f + 1], d["occ_gt"][f : f + 1], d["occ_mask"][f : f + 1])
    results = {
        "occupancy_local": local.compute(),
        "planning": planning.compute(),
        "collision": collision.compute(),
        "occupancy": occupancy.compute(),
        "qa": qa.compute(),
        "meta_action": meta.compute(),
    }
    # allow_nan=False: results use None, never NaN, so they are strict JSON.
    return json.loads(json.dumps({k: dataclasses.asdict(v) for k, v in results.items()}, allow_nan=False))


def main(argv: list[str]) -> int:
    rank, world, init_file, out = int(argv[1]), int(argv[2]), argv[3], argv[4]
    torch.distributed.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=world
    )
    try:
        results = compute_results(rank, world)
    finally:
        torch.distributed.destroy_process_group()
    with open(out, "w") as f:
        json.dump(results, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
