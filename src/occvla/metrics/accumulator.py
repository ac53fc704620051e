"""The base of every metric accumulator: named sum-states, device-following, distributed reduction.

Every metric in this package is a sum over frames (errors, counts, confusion matrices), so the
dataset-level value is a function of sums. That is what makes the metrics exact under data
parallelism: each process sums its shard, `compute()` all-reduces the sums (when
`torch.distributed` is initialised) and only then divides — never an average of per-process
averages.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from occvla.config_validation import require_bool

PERCENT = 100.0  # results give rates, accuracies and IoUs in percent, as the paper's tables do


def _is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def _communication_device() -> torch.device:
    # NCCL reduces CUDA tensors only; gloo (and the CPU test path) reduces CPU tensors.
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_sum(tensors: dict[str, torch.Tensor], group=None) -> dict[str, torch.Tensor]:
    """Summed copies of `tensors` across the processes of `group`; the inputs are not modified.

    Without an initialised process group this returns plain copies, so callers need no branch.
    """
    if not _is_distributed():
        return {name: t.detach().clone() for name, t in tensors.items()}
    device = _communication_device()
    reduced = {}
    for name, t in tensors.items():
        buffer = t.detach().to(device, copy=True)
        dist.all_reduce(buffer, op=dist.ReduceOp.SUM, group=group)
        reduced[name] = buffer.to(t.device)
    return reduced


class SumAccumulator:
    """Holds sum-states created by `_add_state`; `update` lives in the subclass.

    States follow the device of the tensors given to `update` (`_follow`), so one accumulator works
    on CPU or GPU without being told. `compute()` in subclasses reads `self._reduced_states()`:
    under torch.distributed that is a collective, so every process must call `compute()` (the
    same number of times, in the same order of metrics) — also a process that saw no data.
    `sync=False` makes `compute()` local (this process's data only, no collective), e.g. for a
    validation pass that runs on rank 0 alone.
    """

    def __init__(self, process_group=None, sync: bool = True) -> None:
        require_bool(type(self).__name__, "sync", sync)
        self._states: dict[str, torch.Tensor] = {}
        self._defaults: dict[str, torch.Tensor] = {}
        self._process_group = process_group
        self._sync = sync

    def _add_state(self, name: str, default: torch.Tensor) -> None:
        self._defaults[name] = default.clone()
        self._states[name] = default.clone()

    def _follow(self, device: torch.device) -> None:
        for name, t in self._states.items():
            if t.device != device:
                self._states[name] = t.to(device)

    def _state(self, name: str) -> torch.Tensor:
        return self._states[name]

    def reset(self) -> None:
        device = next(iter(self._states.values())).device
        self._states = {name: t.clone().to(device) for name, t in self._defaults.items()}

    def _reduced_states(self) -> dict[str, torch.Tensor]:
        """States summed over all processes (this one's alone when sync=False), on the CPU."""
        if not self._sync:
            return {name: t.detach().cpu().clone() for name, t in self._states.items()}
        return {name: t.cpu() for name, t in all_reduce_sum(self._states, self._process_group).items()}
