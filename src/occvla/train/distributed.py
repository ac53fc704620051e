"""Process-group set-up and the parallel wrappers, applied from outside the model.

One process (no torchrun) runs without a process group. Under `torchrun` the usual environment
(RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT) is read; the backend is NCCL on CUDA and gloo on
CPU (the CPU path is what the tests exercise with 2 processes).

FSDP2 shards every "shard unit" (the decoder layers the caller names, e.g. Gemma2 and SigLIP
layers) with its own `fully_shard`, then the root, as torchtitan does; DDP wraps the root. The
model never learns it is being parallelised.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
    CheckpointImpl,
    apply_activation_checkpointing,
    checkpoint_wrapper,
)
from torch.distributed.device_mesh import init_device_mesh
from torch.distributed.fsdp import FSDPModule, MixedPrecisionPolicy, fully_shard
from torch.nn.parallel import DistributedDataParallel

from occvla.train.config import ParallelStrategy


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the torchrun process group if there is one; pick this process's device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo", device_id=device if device.type == "cuda" else None)
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def teardown_distributed() -> None:
    if dist.is_initialized():
        # The barrier keeps a fast rank from tearing gloo down under a slower one (which aborts it).
        dist.barrier()
        dist.destroy_process_group()


def comm_device() -> torch.device:
    """Where collective buffers must live: NCCL reduces CUDA tensors only, gloo CPU tensors."""
    if dist.is_initialized() and dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean over ranks (gloo has no AVG op, so SUM then divide), on the input's device."""
    if dist.is_initialized() and dist.get_world_size() > 1:
        buffer = values.to(comm_device(), copy=True)
        dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
        buffer /= dist.get_world_size()
        return buffer.to(values.device)
    return values


@contextlib.contextmanager
def gathered_for_inference(train_module: nn.Module):
    """Eval mode, no grad, and (under FSDP2) the root's own parameters gathered, so the bare model's
    `predict` / `reconstruct` can run; decoder layers gather themselves in their forward."""
    fsdp_root = train_module if isinstance(train_module, FSDPModule) else None
    was_training = train_module.training
    train_module.eval()
    if fsdp_root is not None:
        fsdp_root.unshard()
    try:
        with torch.no_grad():
            yield
    finally:
        if fsdp_root is not None:
            fsdp_root.reshard()
        train_module.train(was_training)


def apply_activation_checkpoint(model: nn.Module, unit_types: tuple[type[nn.Module], ...]) -> None:
    """Recompute each shard unit's activations in backward (non-reentrant, works under FSDP2)."""
    if not unit_types:
        return
    apply_activation_checkpointing(
        model,
        checkpoint_wrapper_fn=lambda m: checkpoint_wrapper(m, checkpoint_impl=CheckpointImpl.NO_REENTRANT),
        check_fn=lambda m: isinstance(m, unit_types),
    )


def wrap_for_training(
    module: nn.Module,
    strategy: ParallelStrategy,
    info: DistInfo,
    shard_units: Iterable[nn.Module],
    bf16_params: bool,
    find_unused_parameters: bool,
) -> nn.Module:
    """Returns the module to call for training. `module` must already be on `info.device`."""
    if not dist.is_initialized():
        return module
    if strategy is ParallelStrategy.DDP:
        device_ids = [info.device.index] if info.device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=find_unused_parameters)
    mesh = init_device_mesh(info.device.type, (info.world_size,))
    # bf16 compute with fp32 gradient reduction is FSDP2's mixed precision; CPU stays fp32.
    policy = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32) if bf16_params else MixedPrecisionPolicy()
    for unit in shard_units:
        fully_shard(unit, mesh=mesh, mp_policy=policy)
    fully_shard(module, mesh=mesh, mp_policy=policy)
    return module
