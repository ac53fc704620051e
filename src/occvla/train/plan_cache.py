"""Stage 3's cache of the meta actions the trained VLM predicts for every training frame.

The paper trains the planning head on the VLM's *predicted* meta actions, so the head learns to plan
from what it will be given at inference. Generating a chain of thought per frame per step would
dominate stage 3, so the predictions are made once, before the first step (each process predicts a
strided share of the frames; the ids are all-gathered as a tensor), written to
`<run>/plan_cache.json` and swapped into every batch in place of the labelled meta action.

A resumed run reuses the file when it was made from the same starting weights (the SHA-256 of the
checkpoint's model file, or "random-init"), so the cache never silently goes stale.

`FeatureCache` holds the other thing stage 3 reads from the frozen VLM: each training frame's pooled
visual vector (the planning head's visual input). Nothing but the head trains in stage 3 and the
frames are not augmented, so the vector of a frame is the same at every step; computing it once
(one prefill per frame, before the first step) instead of in every step's forward makes a step the
head's MLP alone, so a schedule of thousands of steps costs what tens did. It lives in memory only
(a resumed run recomputes it: a prefill per frame, what one epoch of the uncached loss cost). A head
that does not read the vector (`PlanningHeadConfig.use_visual` off) gets `FeatureCache.unread`: zeros,
no prefill.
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


def _equal_share(total: int) -> tuple[list[int], list[int]]:
    """(this process's strided share of `total` items, that share padded to every process's length).
    Both caches run the model once per padded item: under FSDP2 every forward gathers each layer's
    parameters with every process, and synced generation all-reduces at each step
    (OccVLA._sharded_across_processes), so every process must make the same calls. A shorter share
    repeats its last item; its extra results are dropped again (results[: len(share)])."""
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    mine = list(range(rank, total, world))
    per_rank = -(-total // world)
    padded = mine + [mine[-1] if mine else 0] * (per_rank - len(mine)) if total else []
    return mine, padded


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
        mine, padded = _equal_share(len(dataset))
        rows = []
        for start in range(0, len(padded), batch_size):
            chunk = padded[start : start + batch_size]
            batch: DrivingBatch = collate([dataset[i] for i in chunk]).to(device)
            prediction = model.predict(batch.observation)
            for i, action, parsed in zip(chunk, prediction.meta_actions, prediction.meta_action_parsed, strict=True):
                rows.append([i, int(action.velocity), int(action.direction), int(parsed)])
        rows = rows[: len(mine)]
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


class FeatureCache:
    """Pooled visual vectors (the planning head's visual input) of every training frame, by sample
    token, computed by the frozen VLM's prefill exactly as the uncached stage-3 loss computes them
    (`OccVLA.prefill` + `OccVLA.pooled_visual` on the generation layout, as `predict` sees them)."""

    def __init__(self, features_ND: torch.Tensor, row_of: dict[str, int]):
        self.features_ND = features_ND
        self.row_of = row_of

    def __len__(self) -> int:
        return len(self.row_of)

    @classmethod
    def build(cls, model: nn.Module, dataset, collate, token_of: Callable[[int], str], device: torch.device,
              batch_size: int) -> FeatureCache:
        """Each process prefills a strided share of `dataset` (one item per frame) and every process
        ends with all of them (all-gathered), kept on `device` in float32."""
        mine, padded = _equal_share(len(dataset))
        chunks = []
        was_training = model.training
        model.eval()
        try:
            with torch.no_grad():
                for start in range(0, len(padded), batch_size):
                    chunk = padded[start : start + batch_size]
                    observation = collate([dataset[i] for i in chunk]).observation.to(device)
                    out = model.prefill(observation)
                    chunks.append(model.pooled_visual(out.final_hidden_BLD, observation.prompt_ids_BP).float())
        finally:
            model.train(was_training)
        width = model.config.planning.visual_dim
        local_ND = torch.cat(chunks)[: len(mine)] if chunks else torch.zeros(0, width, device=device)
        index_N, features_ND = _gather_features(torch.tensor(mine, dtype=torch.long), local_ND, len(dataset))
        row_of = {token_of(int(i)): row for row, i in enumerate(index_N.tolist())}
        return cls(features_ND.to(device), row_of)

    @classmethod
    def unread(cls, num_items: int, token_of: Callable[[int], str], width: int, device: torch.device) -> FeatureCache:
        """Zeros for every item: the vectors of a planning head built without the visual input, which
        reads only their shape (`PlanningHead.forward`), so no VLM prefill is spent on them."""
        row_of = {token_of(i): i for i in range(num_items)}
        return cls(torch.zeros(num_items, width, dtype=torch.float32, device=device), row_of)

    def lookup(self, sample_tokens: list[str]) -> torch.Tensor | None:
        """(B, D) float32 on the cache's device, or None when any frame is not cached (a validation
        batch: those frames are not training frames)."""
        rows = [self.row_of.get(t) for t in sample_tokens]
        if any(r is None for r in rows):
            return None
        return self.features_ND[torch.tensor(rows, dtype=torch.long, device=self.features_ND.device)]


def _gather_features(index_N: torch.Tensor, features_ND: torch.Tensor, total: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every process's (dataset index, feature row) pairs, concatenated; padded rows dropped."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return index_N, features_ND
    world = dist.get_world_size()
    per_rank = -(-total // world)
    device = comm_device()
    padded_index = torch.full((per_rank,), _MISSING, dtype=torch.long, device=device)
    padded_index[: index_N.shape[0]] = index_N.to(device)
    padded = torch.zeros(per_rank, features_ND.shape[1], dtype=torch.float32, device=device)
    padded[: features_ND.shape[0]] = features_ND.to(device)
    indices = [torch.empty_like(padded_index) for _ in range(world)]
    rows = [torch.empty_like(padded) for _ in range(world)]
    dist.all_gather(indices, padded_index)
    dist.all_gather(rows, padded)
    index_all, rows_all = torch.cat(indices).cpu(), torch.cat(rows)
    keep = index_all != _MISSING
    return index_all[keep], rows_all[keep.to(rows_all.device)]
