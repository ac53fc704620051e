"""The accumulators follow their inputs onto a GPU and give the CPU's results there."""

import importlib.util
from pathlib import Path

import pytest
import torch

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]
WORKER = Path(__file__).resolve().parent / "dist_metrics_worker.py"


def _worker():
    spec = importlib.util.spec_from_file_location("dist_metrics_worker", WORKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_metrics_on_cuda_equal_cpu():
    worker = _worker()
    reference = worker.compute_results(rank=0, world=1)
    on_gpu = worker.compute_results(rank=0, world=1, data=worker.to_device(worker.make_data(), "cuda"))
    # Counts are exact on any device; float64 L2 sums agree to rounding.
    for name in ("occupancy", "meta_action", "collision", "qa"):
        assert on_gpu[name] == reference[name], name
    for key in ("l2_mean_upto_horizon_m", "l2_at_horizon_m"):
        assert on_gpu["planning"][key] == pytest.approx(reference["planning"][key], rel=1e-12)
