"""Stage 3's cache of the meta actions the trained VLM predicts for every training frame.

The paper trains the planning head on the VLM's *predicted* meta actions, so the head learns to plan
from what it will be given at inference. Generating a chain of thought per frame per step would
dominate stage 3, so the predictions are made once, before the first step (each process predicts a
strided share of the frames; the ids are all-gathered as a tensor), written to
`<run>/plan_cache.json` and swapped into every batch in place of the labelled meta action.

A resumed run reuses the file when it was made from the same starting weights (the SHA-256 of the
checkpoint's model file, or "random-init"), so the cache never silently goes stale.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from occvla.atomic_write import write_text_atomic
from occvla.data.batch import DrivingBatch
from occvla.data.errors import DataFormatError
from occvla.train.distributed import comm_device

PLAN_CACHE_FILE = "plan_cache.json"
FORMAT = "occvla-plan-cache-v1"
# Per frame, all-gathered: dataset item index, velocity id, direction id, parsed flag.
_FIELDS = 4
_MISSING = -1


@dataclass(frozen=True)
class CachedAction:
    velocity: int
    direction: int
    parsed: bool


def _gather_rows(rows_N4: torch.Tensor, total: int) -> torch.Tensor:
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return rows_N4
    world = dist.get_world_size()
    per_rank = -(-total // world)
    padded = torch.full((per_rank, _FIELDS), _MISSING, dtype=torch.long)
    padded[: rows_N4.shape[0]] = rows_N4
    padded = padded.to(comm_device())
    gathered = [torch.empty_like(padded) for _ in range(world)]
    dist.all_gather(gathered, padded)
    stacked = torch.cat(gathered).cpu()
    return stacked[stacked[:, 0] != _MISSING]


class PlanCache:
    def __init__(self, entries: dict[str, CachedAction], source: str):
        self.entries = entries
        self.source = source

    @classmethod
    def build(cls, model: nn.Module, dataset, collate, token_of: Callable[[int], str], device: torch.device,
              batch_size: int, source: str) -> PlanCache:
        """Predict every item of `dataset` (one per frame: the stage-3 dataset holds CoT items only)."""
        rank = dist.get_rank() if dist.is_initialized() else 0
        world = dist.get_world_size() if dist.is_initialized() else 1
        mine = list(range(rank, len(dataset), world))
        rows = []
        for start in range(0, len(mine), batch_size):
            chunk = mine[start : start + batch_size]
            batch: DrivingBatch = collate([dataset[i] for i in chunk]).to(device)
            prediction = model.predict(batch.observation)
            for i, action, parsed in zip(chunk, prediction.meta_actions, prediction.meta_action_parsed, strict=True):
                rows.append([i, int(action.velocity), int(action.direction), int(parsed)])
        rows_N4 = torch.tensor(rows, dtype=torch.long).reshape(-1, _FIELDS)
        all_rows = _gather_rows(rows_N4, len(dataset))
        entries = {}
        for index, velocity, direction, parsed in all_rows.tolist():
            entries[token_of(index)] = CachedAction(velocity, direction, bool(parsed))
        return cls(entries, source)

    def save(self, path: Path) -> None:
        content = {
            "format": FORMAT,
            "source": self.source,
            "entries": {k: [v.velocity, v.direction, v.parsed] for k, v in sorted(self.entries.items())},
        }
        write_text_atomic(path, json.dumps(content, indent=0), tmp=Path(path).with_name(Path(path).name + ".tmp"))

    @classmethod
    def load(cls, path: Path) -> PlanCache:
        try:
            content = json.loads(Path(path).read_text())
            if content.get("format") != FORMAT:
                raise DataFormatError(f"{path}: format {content.get('format')!r}, expected {FORMAT!r}")
            entries = {k: CachedAction(int(v), int(d), bool(p)) for k, (v, d, p) in content["entries"].items()}
            return cls(entries, str(content["source"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"{path}: not a valid plan cache ({exc})") from exc

    @property
    def parsed_fraction(self) -> float:
        return sum(a.parsed for a in self.entries.values()) / max(len(self.entries), 1)

    def apply(self, batch: DrivingBatch) -> DrivingBatch:
        """The batch with its target meta-action ids replaced by the cached predictions (the planner
        is taught from what the VLM says, not from the label; the observation is unchanged)."""
        missing = [t for t in batch.sample_tokens if t not in self.entries]
        if missing:
            raise DataFormatError(f"plan cache has no prediction for frame(s) {missing[:3]}")
        device = batch.targets.meta_velocity_B.device
        actions = [self.entries[t] for t in batch.sample_tokens]
        targets = replace(
            batch.targets,
            meta_velocity_B=torch.tensor([a.velocity for a in actions], dtype=torch.long, device=device),
            meta_direction_B=torch.tensor([a.direction for a in actions], dtype=torch.long, device=device),
        )
        return replace(batch, targets=targets)


def load_or_build(
    run_dir: Path, model: nn.Module, dataset, collate, token_of: Callable[[int], str], device: torch.device,
    batch_size: int, source: str,
) -> PlanCache:
    path = Path(run_dir) / PLAN_CACHE_FILE
    if path.is_file():
        cache = PlanCache.load(path)
        if cache.source == source:
            return cache
    cache = PlanCache.build(model, dataset, collate, token_of, device, batch_size, source)
    rank = dist.get_rank() if dist.is_initialized() else 0
    if rank == 0:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        cache.save(path)
    if dist.is_initialized():
        dist.barrier()
    return cache
