"""Stage 3's cache of the frozen VLM's pooled visual vectors (`plan_cache.FeatureCache`): every
process ends with every training frame's vector, each process runs the same number of prefills (FSDP2
gathers parameters inside them), and a frame it does not hold is answered with None (validation).

The VLM is a stub here whose "pooled vector" of frame i is known (i, -i, 2 i, ...); the real prefill
is pinned against the uncached stage-3 loss in test_occvla_stages.py."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from occvla.train.plan_cache import FeatureCache

WIDTH = 3


@dataclass
class _Observation:
    frame_B: torch.Tensor
    prompt_ids_BP: torch.Tensor

    def to(self, device):
        return self


def _collate(frames: list[int]) -> SimpleNamespace:
    frame_B = torch.tensor(frames)
    return SimpleNamespace(observation=_Observation(frame_B, torch.zeros(len(frames), 1, dtype=torch.long)))


def _vector_of(frame_B: torch.Tensor) -> torch.Tensor:
    return frame_B[:, None].float() * torch.tensor([1.0, -1.0, 2.0])


class _StubVLM(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.config = SimpleNamespace(planning=SimpleNamespace(visual_dim=WIDTH))
        self.prefills = 0
        self.modes: list[bool] = []

    def prefill(self, observation: _Observation):
        self.prefills += 1
        self.modes.append(self.training)
        return SimpleNamespace(final_hidden_BLD=observation.frame_B)

    def pooled_visual(self, final_hidden, prompt_ids_BP):
        return _vector_of(final_hidden)


def _token(i: int) -> str:
    return f"frame{i:03d}"


def test_one_process_caches_every_frame_in_eval_mode():
    model = _StubVLM().train()
    cache = FeatureCache.build(model, list(range(7)), _collate, _token, torch.device("cpu"), batch_size=3)
    assert len(cache) == 7 and model.prefills == 3
    assert model.modes == [False] * 3 and model.training  # prefilled in eval mode, mode restored
    assert torch.equal(cache.lookup([_token(5), _token(0)]), _vector_of(torch.tensor([5, 0])))
    assert cache.lookup([_token(1), "a validation frame"]) is None


def _worker(rank: int, world: int, init_file: str, frame_counts: tuple[int, ...], out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        for frames in frame_counts:
            model = _StubVLM()
            cache = FeatureCache.build(model, list(range(frames)), _collate, _token, torch.device("cpu"), batch_size=2)
            every = [_token(i) for i in range(frames)]
            torch.save({"prefills": model.prefills, "features": cache.lookup(every), "size": len(cache)},
                       Path(out_dir) / f"frames{frames}_rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_processes_each_end_with_every_frame_after_equal_prefill_counts(tmp_path):
    # 5 frames over 2 processes: shares of 3 and 2, so the shorter share runs a padding prefill;
    # 1 frame: the second process holds none of its own and still prefills once.
    world, frame_counts = 2, (5, 1)
    mp.spawn(_worker, args=(world, str(tmp_path / "init"), frame_counts, str(tmp_path)), nprocs=world, join=True)
    for frames in frame_counts:
        results = [torch.load(tmp_path / f"frames{frames}_rank{r}.pt") for r in range(world)]
        per_process = math.ceil(frames / world)
        assert results[0]["prefills"] == results[1]["prefills"] == math.ceil(per_process / 2)  # batches of 2
        for result in results:
            assert result["size"] == frames
            assert torch.equal(result["features"], _vector_of(torch.arange(frames)))
