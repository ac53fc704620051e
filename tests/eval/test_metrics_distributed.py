"""Every metric reduced across 2 gloo processes equals the single-process result on all data."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

WORKER = Path(__file__).resolve().parent / "dist_metrics_worker.py"
WORLD = 2
TIMEOUT_S = 120


def _load_worker():
    spec = importlib.util.spec_from_file_location("dist_metrics_worker", WORKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _assert_same(a, b, path="result"):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        # float64 sums in a different order: equal to rounding.
        assert math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12), f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def test_two_process_reduction_equals_single_process(tmp_path):
    init_file = tmp_path / "init"
    outs = [tmp_path / f"rank{r}.json" for r in range(WORLD)]
    procs = [
        subprocess.Popen([sys.executable, str(WORKER), str(r), str(WORLD), str(init_file), str(outs[r])])
        for r in range(WORLD)
    ]
    for p in procs:
        assert p.wait(timeout=TIMEOUT_S) == 0
    reference = _load_worker().compute_results(rank=0, world=1)
    # The data must exercise the metrics, or this test could not fail.
    assert reference["planning"]["num_frames"] == 6 and reference["planning"]["num_frames_skipped"] == 1
    # UniAD's frame set holds the partial frame too (its valid steps summed, all 7 in the denominator).
    assert reference["planning"]["num_frames_uniad"] == reference["collision"]["num_frames_uniad"] == 7
    assert reference["planning"]["l2_per_waypoint_uniad_m"][:4] != reference["planning"]["l2_per_waypoint_m"][:4]
    assert 0 < reference["collision"]["rate_at_horizon_pct"]["at_3s"] < 100
    assert 0 < reference["collision"]["rate_any_upto_horizon_pct"]["at_3s"] < 100
    assert reference["qa"]["num_questions"] == 21
    for rank, out in enumerate(outs):
        result = json.loads(out.read_text())
        # sync=False: this rank's shard only, as computed without any process group.
        shard = _load_worker().compute_results(rank=rank, world=WORLD)
        _assert_same(result.pop("occupancy_local"), shard["occupancy"])
        assert shard["occupancy"]["num_voxels"] < reference["occupancy"]["num_voxels"]
        reference_synced = {k: v for k, v in reference.items() if k != "occupancy_local"}
        _assert_same(result, reference_synced)  # every rank sees the reduced, dataset-level result
