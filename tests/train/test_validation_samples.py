"""Which samples the periodic validation scores: spread evenly over the split (a split is stored scene
by scene, so its first samples are a few frames of one scene), the same every pass, disjoint across
ranks, and wrapping round a split smaller than the pass."""

import torch

from occvla.train.distributed import DistInfo
from occvla.train.validation import _val_indices


def _rank(rank: int, world_size: int) -> DistInfo:
    return DistInfo(rank=rank, world_size=world_size, local_rank=rank, device=torch.device("cpu"))


def test_one_process_spreads_its_micro_batches_over_the_whole_split():
    assert _val_indices(100, micro_batch=2, batches=4, info=_rank(0, 1)) == [[0, 12], [25, 37], [50, 62], [75, 87]]


def test_ranks_take_disjoint_samples_that_together_span_the_split():
    per_rank = [_val_indices(1000, micro_batch=2, batches=3, info=_rank(r, 2)) for r in range(2)]
    flat = [i for batches in per_rank for batch in batches for i in batch]
    assert len(set(flat)) == 12 and min(flat) == 0 and max(flat) >= 1000 * 11 // 12
    assert per_rank[0][0] == [0, 83] and per_rank[1][0] == [166, 250]


def test_a_split_smaller_than_the_pass_wraps_round_so_every_rank_gets_full_batches():
    assert _val_indices(3, micro_batch=2, batches=2, info=_rank(0, 1)) == [[0, 1], [2, 0]]
    assert _val_indices(3, micro_batch=2, batches=1, info=_rank(1, 2)) == [[2, 0]]
