"""One rank of the 2-process checkpoint test: `python checkpoint_worker.py RANK WORLD INIT_FILE ROOT OUT_JSON`.

Every rank trains the same toy model one step (same weights everywhere, as under DDP), seeds its own
RNG streams, and calls `save_checkpoint` collectively; then it draws the numbers that must come again,
rebuilds a different model and optimizer, calls `load_training_state` collectively, and writes what
came back (weights, optimizer state and RNG draws equal to before or not) to OUT_JSON.
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from occvla.models.checkpoint import TrainerState
from occvla.train import checkpoint as ckpt


def _model_and_optimizer(seed: int):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    optimizer = torch.optim.AdamW([{"params": model.parameters(), "name": "all", "peak_lr": 1e-2}], lr=1e-2)
    model(torch.randn(3, 4)).square().sum().backward()
    optimizer.step()
    return model, optimizer


def _draws() -> list[float]:
    return [random.random(), float(np.random.standard_normal()), float(torch.rand(1))]


def main(argv: list[str]) -> int:
    rank, world, init_file, root, out = int(argv[0]), int(argv[1]), argv[2], Path(argv[3]), Path(argv[4])
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    model, optimizer = _model_and_optimizer(0)
    random.seed(100 + rank), np.random.seed(100 + rank), torch.manual_seed(100 + rank)
    np.random.standard_normal()  # the legacy generator now holds a cached second gaussian
    state = TrainerState(step=3, samples_seen=12, world_size=world, schedule={"step": 3}, config={"seed": 0})
    path = ckpt.save_checkpoint(root, model, optimizer, state, keep_last=2)
    expected = _draws()
    other, other_optimizer = _model_and_optimizer(1)
    restored = ckpt.load_training_state(path, other, other_optimizer)
    saved, loaded = optimizer.state_dict(), other_optimizer.state_dict()
    result = {
        "step": restored.step,
        "rng_equal": _draws() == expected,
        "weights_equal": all(torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                                other.state_dict().values(), strict=True)),
        "optimizer_equal": all(torch.equal(saved["state"][p][k], loaded["state"][p][k])
                               for p in saved["state"] for k in ("exp_avg", "exp_avg_sq", "step")),
        "files": sorted(f.name for f in path.iterdir()),
    }
    out.write_text(json.dumps(result))
    torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
