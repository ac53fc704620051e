"""One rank of the 2-process checkpoint tests: `python checkpoint_worker.py RANK WORLD INIT_FILE ROOT OUT_JSON`.

Two collective save-then-load rounds in one gloo group (one spawn: the imports are the cost):

- "replicated" (ROOT/replicated): every rank trains the same toy model one step (same weights
  everywhere, as under DDP), seeds its own RNG streams, and calls `save_checkpoint` collectively; then
  it draws the numbers that must come again, rebuilds a different model and optimizer, calls
  `load_training_state` collectively, and reports what came back (weights, optimizer state and RNG
  draws equal to before or not). Around the real functions (which still run) it also records what
  this rank held of the gathered state during the save and which tensor files it read in the load.
- "fsdp2" (ROOT/fsdp2): the same toy model sharded by the loop's own FSDP2 wrapper over the group;
  rank 0 reports the saved weights against the full (all-gathered) parameters, every rank whether its
  own parameter and optimizer shards came back after loading into a differently initialised model.

Both are written to OUT_JSON.
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from occvla.models.checkpoint import MODEL_FILE, TrainerState
from occvla.train import checkpoint as ckpt
from occvla.train.config import ParallelStrategy
from occvla.train.distributed import DistInfo, wrap_for_training


def _toy(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))


def _one_step(model: nn.Module) -> torch.optim.Optimizer:
    optimizer = torch.optim.AdamW([{"params": model.parameters(), "name": "all", "peak_lr": 1e-2}], lr=1e-2)
    torch.manual_seed(1234)  # the same batch on every rank
    model(torch.randn(3, 4)).square().sum().backward()
    optimizer.step()
    return optimizer


def _model_and_optimizer(seed: int):
    model = _toy(seed)
    return model, _one_step(model)


def _draws() -> list[float]:
    return [random.random(), float(np.random.standard_normal()), float(torch.rand(1))]


def _tensor_count(obj) -> int:
    if isinstance(obj, torch.Tensor):
        return 1
    if isinstance(obj, dict):
        return sum(_tensor_count(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_count(v) for v in obj)
    return 0


def _observe(name: str, record):
    """Wrap `ckpt.<name>`: the real function runs, `record(args, result)` sees its call. Returns the
    function that puts the real one back."""
    real = getattr(ckpt, name)

    def observed(*args, **kwargs):
        out = real(*args, **kwargs)
        record(args, out)
        return out

    setattr(ckpt, name, observed)
    return lambda: setattr(ckpt, name, real)


def _replicated(rank: int, world: int, root: Path) -> dict:
    gathered: dict[str, int] = {}  # tensors this rank held after each gather of the save
    read: list[str] = []  # tensor files this rank read in the load
    restores = [
        _observe("get_model_state_dict", lambda args, out: gathered.__setitem__("model", _tensor_count(out))),
        _observe("get_optimizer_state_dict", lambda args, out: gathered.__setitem__("optimizer", _tensor_count(out))),
        _observe("read_weights", lambda args, out: read.append(Path(args[0]).name)),
        _observe("load_file", lambda args, out: read.append(Path(args[0]).name)),
    ]
    model, optimizer = _model_and_optimizer(0)
    random.seed(100 + rank), np.random.seed(100 + rank), torch.manual_seed(100 + rank)
    np.random.standard_normal()  # the legacy generator now holds a cached second gaussian
    state = TrainerState(step=3, samples_seen=12, world_size=world, schedule={"step": 3}, config={"seed": 0})
    path = ckpt.save_checkpoint(root, model, optimizer, state, keep_last=2)
    expected = _draws()
    other, other_optimizer = _model_and_optimizer(1)
    restored = ckpt.load_training_state(path, other, other_optimizer)
    for restore in restores:
        restore()
    saved, loaded = optimizer.state_dict(), other_optimizer.state_dict()
    return {
        "step": restored.step,
        "rng_equal": _draws() == expected,
        "weights_equal": all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                                other.state_dict().values(), strict=True)),
        "optimizer_equal": all(torch.equal(saved["state"][p][k], loaded["state"][p][k])
                               for p in saved["state"] for k in ("exp_avg", "exp_avg_sq", "step")),
        "files": sorted(f.name for f in path.iterdir()),
        "gathered_in_save": gathered,
        "read_in_load": sorted(read),
    }


def _fsdp2(rank: int, world: int, root: Path) -> dict:
    info = DistInfo(rank=rank, world_size=world, local_rank=rank, device=torch.device("cpu"))

    def sharded(seed: int):
        model = wrap_for_training(_toy(seed), ParallelStrategy.FSDP2, info, [], bf16_params=False,
                                  find_unused_parameters=False)
        return model, _one_step(model)

    model, optimizer = sharded(0)
    full = {k: v.full_tensor() for k, v in model.state_dict().items()}  # collective: every rank, same order
    state = TrainerState(step=1, samples_seen=3, world_size=world, schedule={"step": 1}, config={"seed": 0})
    path = ckpt.save_checkpoint(root, model, optimizer, state, keep_last=1)
    result: dict = {}
    if rank == 0:
        on_disk = load_file(str(path / MODEL_FILE))
        result["saved_keys_equal"] = sorted(on_disk) == sorted(full)
        result["saved_is_full"] = all(k in on_disk and torch.equal(on_disk[k], v) for k, v in full.items())
    other, other_optimizer = sharded(1)
    ckpt.load_training_state(path, other, other_optimizer)
    mine, back = model.state_dict(), other.state_dict()
    result["shards_equal"] = all(torch.equal(mine[k].to_local(), back[k].to_local()) for k in mine)
    saved, loaded = optimizer.state_dict(), other_optimizer.state_dict()
    result["optimizer_shards_equal"] = all(
        torch.equal(saved["state"][p][k].to_local(), loaded["state"][p][k].to_local())
        for p in saved["state"] for k in ("exp_avg", "exp_avg_sq"))
    return result


def main(argv: list[str]) -> int:
    rank, world, init_file, root, out = int(argv[0]), int(argv[1]), argv[2], Path(argv[3]), Path(argv[4])
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    result = {"replicated": _replicated(rank, world, root / "replicated"), "fsdp2": _fsdp2(rank, world, root / "fsdp2")}
    out.write_text(json.dumps(result))
    torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
