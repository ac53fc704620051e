"""One rank of a 2-process FSDP2 run of the loop's own `train()` on a toy task:
`python loop_fsdp2_worker.py RUN_DIR OUT_JSON` (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT in the
environment, as torchrun sets them). Reports which modules of the trained model are FSDP2 modules:
the task's shard units must each be one (sharded apart, so only one unit's parameters are gathered at
a time), besides the loss module around the model that the loop calls."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn
from torch.distributed.fsdp import FSDPModule
from torch.utils.data import Dataset

from occvla.models.outputs import LossOutput
from occvla.models.stage import Stage
from occvla.models.vqvae_config import VQVAEConfig
from occvla.train.config import OptimConfig, ParallelConfig, ParallelStrategy, TrainConfig
from occvla.train.loop import train
from occvla.train.task import ParamGroup, StageTask


class _Frames(Dataset):
    def __len__(self) -> int:
        return 4

    def __getitem__(self, index: int):
        return torch.ones(4), f"frame{index}"


class _Batch:
    def __init__(self, x: torch.Tensor, tokens: list[str]):
        self.x, self.sample_tokens = x, tokens

    def to(self, device, non_blocking: bool = False) -> _Batch:
        return _Batch(self.x.to(device), self.sample_tokens)

    @property
    def batch_size(self) -> int:
        return self.x.shape[0]


def main(argv: list[str]) -> int:
    run_dir, out = Path(argv[0]), Path(argv[1])
    kept: list[nn.Module] = []

    def build(config, info):
        torch.manual_seed(0)
        model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
        kept.append(model)
        return StageTask(
            name="toy", model=model, model_config=VQVAEConfig.tiny(),
            loss_fn=lambda m, batch: LossOutput(total=m(batch.x).pow(2).sum()),
            train_dataset=_Frames(), val_dataset=None,
            collate=lambda items: _Batch(torch.stack([x for x, _ in items]), [t for _, t in items]),
            param_groups=lambda m: [ParamGroup("all", list(m.parameters()))],
            shard_units=lambda m: [m[0], m[2]],
        )

    config = TrainConfig(stage=Stage.VQVAE, global_batch_size=2, micro_batch_size=1, max_steps=1, val_batches=0,
                         checkpoint_every=1, keep_last=1, optim=OptimConfig(lr=0.1, warmup_steps=0))
    config = replace(config, parallel=replace(ParallelConfig(), strategy=ParallelStrategy.FSDP2,
                                              bf16_autocast=False, activation_checkpointing=False))
    train(config, build, run_dir, progress=False)
    model = kept[0]
    out.write_text(json.dumps({name or "root": isinstance(module, FSDPModule)
                               for name, module in model.named_modules()}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
