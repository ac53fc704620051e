"""benchmarks/gpu_check.py (issue 23) is ready before a GPU is: its dry run runs every item on the CPU and
writes JSON that benchmarks/gpu_check_schema.json accepts; an item that fails records its error and the
next one still runs; and nothing the check imports needs the nuScenes devkit, which the GPU machine lacks
(the import is blocked, as it fails there)."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import torch

REPO = Path(__file__).resolve().parents[2]
BENCHMARKS = REPO / "benchmarks"
SCRIPT = BENCHMARKS / "gpu_check.py"
SCHEMA = json.loads((BENCHMARKS / "gpu_check_schema.json").read_text())
ITEMS = ("device_limits", "paper_step", "zero_overhead", "frame_latency", "gpu_tests", "fsdp2_torchrun",
         "train_throughput")

# Makes `import nuscenes` fail as it does on the GPU machine, then imports everything the check runs:
# its modules, gpu_step.py and the modules gpu_step imports inside its functions.
NO_DEVKIT = """
import sys
class NoDevkit:
    def find_spec(self, name, path=None, target=None):
        if name == "nuscenes" or name.startswith("nuscenes."):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked: no nuScenes devkit)")
        return None
sys.meta_path.insert(0, NoDevkit())
try:
    import nuscenes
except ModuleNotFoundError:
    pass
else:
    raise SystemExit("the blocker let nuscenes through")
sys.path.insert(0, sys.argv[1])
import gpu_check, gpu_check_inference, gpu_check_training, gpu_step
import occvla.models.occvla, occvla.train.distributed, occvla.train.occvla_task, support.random_batch
print("imported without the devkit")
"""


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"
    return env


def test_the_check_imports_nothing_that_needs_the_nuscenes_devkit():
    proc = subprocess.run([sys.executable, "-c", NO_DEVKIT, str(BENCHMARKS)], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "imported without the devkit" in proc.stdout


def test_a_failing_item_records_its_error_and_the_next_item_still_runs(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import gpu_check
    from gpu_check_inference import device_limits

    out = tmp_path / "check.json"
    record = gpu_check.Record(out, True, torch.device("cpu"), gpu_check.Settings.dry(60))

    def broken() -> dict:
        raise ZeroDivisionError("planted")

    limits = lambda: device_limits(torch.device("cpu"), torch.float32, 32, 1, 1)  # noqa: E731
    assert not gpu_check.run_items(record, {"paper_step": broken, "device_limits": limits}, budget_s=60)
    doc = json.loads(out.read_text())  # what is on disk, as a cut-off run leaves it
    jsonschema.validate(doc, SCHEMA)
    assert doc["items"]["paper_step"]["status"] == "error"
    assert doc["items"]["paper_step"]["error"].startswith("ZeroDivisionError: planted")
    assert doc["items"]["device_limits"]["status"] == "ok"
    assert doc["items"]["device_limits"]["result"]["matmul_tflops"] > 0
    assert doc["items"]["gpu_tests"]["status"] == "pending"
    # Past its budget an item is not started, and says why.
    assert not gpu_check.run_items(record, {"gpu_tests": limits}, budget_s=0)
    skipped = json.loads(out.read_text())["items"]["gpu_tests"]
    assert skipped["status"] == "skipped" and "budget" in skipped["error"]


@pytest.mark.slow
def test_the_dry_run_runs_every_item_on_the_cpu_and_its_json_fits_the_schema(tmp_path):
    out = tmp_path / "gpu_check.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--out", str(out)], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=900)
    doc = json.loads(out.read_text())
    errors = {name: item["error"] for name, item in doc["items"].items() if item["status"] != "ok"}
    assert proc.returncode == 0 and not errors, (errors, proc.stdout[-3000:], proc.stderr[-3000:])
    jsonschema.validate(doc, SCHEMA)
    assert doc["dry_run"] and doc["complete"] and doc["environment"]["device"] == "cpu"
    for name in ITEMS:  # each item's result is printed as it finishes
        assert f"[{name}] ok in " in proc.stdout
    assert not doc["environment"]["nuscenes_imported"]
    fsdp = doc["items"]["fsdp2_torchrun"]["result"]
    assert fsdp["backend"] == "gloo" and fsdp["world_size"] == 1 and fsdp["fsdp_modules"] > 0
    assert not fsdp["nuscenes_imported"]
    tests = doc["items"]["gpu_tests"]["result"]
    assert tests["skipped"] >= 1 and tests["passed"] == tests["failed"] == tests["errors"] == 0  # no CUDA here
    zero = doc["items"]["zero_overhead"]["result"]
    assert [v["adapters"] for v in zero["variants"]] == ["bottleneck", "none"]
    # The schema is not vacuous: an ok item without one of its numbers is refused.
    broken = copy.deepcopy(doc)
    del broken["items"]["frame_latency"]["result"]["limit_s"]
    with pytest.raises(jsonschema.ValidationError, match="limit_s"):
        jsonschema.validate(broken, SCHEMA)
