"""One rank of a 2-process FSDP2 run of OccVLA's generation, sharded as the training loop shards it:
`python predict_fsdp2_worker.py OUT_JSON` (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT in the environment,
as torchrun sets them). Each process generates a different number of tokens (rank 0 at most 3, rank 1
at most 9), then fills a stage-3 meta-action cache over 5 frames (3 on rank 0, 2 on rank 1, batches of
2): the cache's shares must be padded to the same number of calls, since synced generation
all-reduces at every step; the test waits with a timeout."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny
from occvla.models.stage import Stage
from occvla.train.config import ParallelStrategy
from occvla.train.distributed import DistInfo, gathered_for_inference, wrap_for_training
from occvla.train.occvla_task import shard_units
from occvla.train.plan_cache import PlanCache
from occvla.train.task import LossModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from support.random_batch import random_driving_batch  # noqa: E402

CORPUS = ["Scene: car 12 m ahead (moving).\nHistory: maintain speed, go straight.",
          "Meta action: decelerate, change lane left.", "Past meta action: accelerate, turn left."]


def main(argv: list[str]) -> int:
    out = Path(argv[0])
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    info = DistInfo(rank=rank, world_size=dist.get_world_size(), local_rank=rank, device=torch.device("cpu"))
    tokenizer = build_tiny_tokenizer(CORPUS, vocab_size=300)
    torch.manual_seed(0)  # the same weights on both processes, as a run's are
    config = tiny().with_tokenizer(tokenizer)
    model = OccVLA(config)
    model.attach_tokenizer(tokenizer)
    loss_module = LossModule(model, lambda m, batch: m.compute_loss(batch.observation, batch.targets, Stage.PLANNING_HEAD))
    train_module = wrap_for_training(loss_module, ParallelStrategy.FSDP2, info, shard_units(model),
                                     bf16_params=False, find_unused_parameters=False)
    with gathered_for_inference(train_module):
        observation = random_driving_batch(config, batch_size=2, seed=rank).observation
        texts = model.predict(observation, max_new_tokens=3 if rank == 0 else 9).texts
        cache = PlanCache.build(model, list(range(5)), lambda items: random_driving_batch(
            config, batch_size=len(items), seed=10 + items[0]), lambda i: f"frame{i}", info.device, 2, "test")
    out.write_text(json.dumps({"sharded": model._sharded_across_processes(), "texts": len(texts),
                               "cached": sorted(cache.entries)}))
    dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
