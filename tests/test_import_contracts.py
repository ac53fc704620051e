"""The import contracts of pyproject's [tool.importlinter] (layers pointing down, no cycles between the
modules of a package) hold for the package, and would catch a back-edge or a cycle if one were added:
`make test` runs `lint-imports` too, so this file is what keeps the contracts from passing vacuously."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def _lint(src: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(src))
    return subprocess.run([str(LINT_IMPORTS), "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=REPO,
                          env=env, capture_output=True, text=True)


def test_the_package_keeps_its_import_contracts():
    result = _lint(REPO / "src")
    assert result.returncode == 0, result.stdout[-3000:]
    assert "3 kept, 0 broken" in result.stdout


@pytest.mark.parametrize("module, planted, broken", [
    # a metric that reaches up into evaluation: a back-edge across the layers
    ("metrics/qa.py", "from occvla.eval.evaluate import evaluate", "Layers point down"),
    # the report and the evaluation importing each other, hidden in a function as it once was
    ("eval/results.py", "from occvla.eval.evaluate import evaluate", "No import cycles"),
    # the review page reaching for a trainer: allowed by the layers (review sits above train), not by
    # the contract that keeps the annotation tools off train and eval
    ("review/app.py", "from occvla.train.run_stage import train_stage", "Annotation and review stay off"),
])
def test_a_planted_back_edge_or_cycle_breaks_a_contract(tmp_path, module, planted, broken):
    src = tmp_path / "src"
    shutil.copytree(REPO / "src" / "occvla", src / "occvla", ignore=shutil.ignore_patterns("__pycache__"))
    with open(src / "occvla" / module, "a") as handle:
        handle.write(f"\n\ndef _planted():\n    {planted}  # noqa\n")
    result = _lint(src)
    assert result.returncode != 0
    line = next(line for line in result.stdout.splitlines() if line.startswith(broken))
    assert line.endswith("BROKEN"), result.stdout[-3000:]
