"""Do the tests catch what they claim? Ten planted bugs (issue 15), each applied to a temporary copy of the
source tree, with the test files that should catch it run there (prints a table; not a test).

    python benchmarks/planted_mutants.py [--only WORD ...] [--keyword PYTEST_K] [--no-control]
    python benchmarks/planted_mutants.py --check   # only: is each snippet in its file once, each test file there?

Five of the mutants survived the suite before issue 15 (marked "was survivor"), five were already
caught. A mutant is caught when its tests fail (pytest -x: the first failure ends the run; the table
names it). The control run (the same test files on an unmutated copy) must pass, or "caught" would mean
nothing. Each mutant is an exact snippet replacement; a snippet that is no longer in the source stops
the script naming it (the source moved on: update the snippet).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # under src/occvla/
    old: str
    new: str
    tests: tuple[str, ...]
    was_survivor: bool


MUTANTS = (
    Mutant("gradient accumulation scaling removed", "train/loop.py",
           "(out.total / accum).backward()", "out.total.backward()",
           ("tests/train/test_vqvae_training.py",), True),
    Mutant("BEV positional encoding multiplied by 0", "models/occupancy_stream.py",
           "h_QD = self.queries_QD + self.bev_pe_QD.to(", "h_QD = self.queries_QD + 0 * self.bev_pe_QD.to(",
           ("tests/models/test_stream.py",), True),
    Mutant("checkpoint verify hashes only model.safetensors", "models/checkpoint.py",
           'if sha256_of(file) != entry["sha256"]:', 'if name == MODEL_FILE and sha256_of(file) != entry["sha256"]:',
           ("tests/train/test_checkpoint.py",), True),
    Mutant("labeller turn threshold 45 -> 60 deg", "data/labeller.py",
           "turn_heading_deg: float = 45.0", "turn_heading_deg: float = 60.0",
           ("tests/data/test_labeller.py", "tests/data/test_labeller_agreement.py"), True),
    Mutant("labeller lane-change offset 1.75 -> 2.5 m", "data/labeller.py",
           "lane_change_offset_m: float = 1.75", "lane_change_offset_m: float = 2.5",
           ("tests/data/test_labeller.py", "tests/data/test_labeller_agreement.py"), True),
    Mutant("query RoPE removed", "models/occupancy_stream.py",
           "q_BHQd = q_BHQd * cos + rotate_half(q_BHQd) * sin", "q_BHQd = q_BHQd",
           ("tests/models/test_stream.py",), False),
    Mutant("confusion matrix transposed", "metrics/occupancy.py",
           "pair_ids = gt.to(torch.int32) * num_classes + pred.to(torch.int32)",
           "pair_ids = pred.to(torch.int32) * num_classes + gt.to(torch.int32)",
           ("tests/eval/test_occupancy_metrics.py", "tests/eval/test_meta_action_metrics.py"), False),
    Mutant("ST-P3 mean over all 6 waypoints at every horizon", "metrics/planning.py",
           "return l2_T[..., :waypoint].mean(dim=-1)", "return l2_T.mean(dim=-1)",
           ("tests/eval/test_planning_metrics.py",), False),
    Mutant("labeller decelerate threshold 0.67 -> 1.0", "data/labeller.py",
           "decelerate_mps2: float = 0.67", "decelerate_mps2: float = 1.0",
           ("tests/data/test_labeller.py", "tests/data/test_labeller_agreement.py"), False),
    Mutant("checkpoint verify without any SHA-256 check", "models/checkpoint.py",
           'if sha256_of(file) != entry["sha256"]:', 'if False and sha256_of(file) != entry["sha256"]:',
           ("tests/train/test_checkpoint.py",), False),
)


def _problems(mutants: list[Mutant]) -> list[str]:
    """What stops a mutant from applying: its snippet not in its file exactly once, or a test file gone."""
    problems = []
    for m in mutants:
        path = REPO / "src" / "occvla" / m.file
        found = path.read_text().count(m.old) if path.is_file() else 0
        if found != 1:
            problems.append(f"{m.name}: the snippet {m.old!r} is in src/occvla/{m.file} {found} times, not once")
        problems += [f"{m.name}: no test file {t}" for t in m.tests if not (REPO / t).is_file()]
    return problems


def _copy(dest: Path) -> None:
    for part in ("src", "tests"):
        shutil.copytree(REPO / part, dest / "main" / part, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    shutil.copy2(REPO / "pyproject.toml", dest / "main")
    shutil.copy2(REPO / "README.md", dest / "main")  # the labeller test reads its agreement row
    if (REPO.parent / "shared").is_dir():
        (dest / "shared").symlink_to(REPO.parent / "shared")  # the tests' data (tests/train/conftest.py)


def _run_tests(tree: Path, tests: tuple[str, ...], keyword: str | None) -> tuple[bool, str, float]:
    """(passed, first failure, seconds); the copy's src/ is imported, ahead of the editable install."""
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    t0 = time.perf_counter()
    select = ["-k", keyword] if keyword else []
    proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", "-rfE",
                           *select, *tests], cwd=tree, env=env, capture_output=True, text=True)
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", proc.stdout, re.M)
    return proc.returncode == 0, (failed[0] if failed else proc.stdout.strip().splitlines()[-1]), time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", help="mutants whose name contains one of these words")
    parser.add_argument("--no-control", action="store_true", help="skip the unmutated control runs")
    parser.add_argument("--keyword", "-k", help="run only the tests pytest -k selects (does that test catch it?)")
    parser.add_argument("--check", action="store_true", help="only check that every mutant applies; run nothing")
    args = parser.parse_args()
    mutants = [m for m in MUTANTS if not args.only or any(w in m.name for w in args.only)]
    problems = _problems(mutants)
    if problems:
        raise SystemExit("\n".join(problems))
    if args.check:
        print(f"{len(mutants)} mutants: each snippet is in its file once and every test file exists")
        return
    rows = []
    with tempfile.TemporaryDirectory(prefix="planted-mutants-") as tmp:
        if not args.no_control:
            control = Path(tmp) / "control"
            _copy(control)
            for tests in sorted({m.tests for m in mutants}):
                passed, failure, seconds = _run_tests(control / "main", tests, args.keyword)
                print(f"control (unmutated) {' '.join(tests)}: {'passed' if passed else 'FAILED ' + failure} "
                      f"({seconds:.0f} s)", flush=True)
                if not passed:
                    raise SystemExit("the unmutated tests fail: no mutant result would mean anything")
        for m in mutants:
            root = Path(tmp) / re.sub(r"\W+", "_", m.name)
            _copy(root)
            path = root / "main" / "src" / "occvla" / m.file
            path.write_text(path.read_text().replace(m.old, m.new))
            passed, failure, seconds = _run_tests(root / "main", m.tests, args.keyword)
            rows.append((m, "survived" if passed else "caught", "" if passed else failure, seconds))
            print(f"{m.name}: {rows[-1][1]} ({seconds:.0f} s) {rows[-1][2]}", flush=True)
            shutil.rmtree(root)
    print("\n| mutant | before issue 15 | result | first failing test | s |\n|---|---|---|---|---:|")
    for m, result, failure, seconds in rows:
        print(f"| {m.name} | {'survived' if m.was_survivor else 'caught'} | {result} | `{failure}` | {seconds:.0f} |")
    caught = sum(r[1] == "caught" for r in rows)
    print(f"\n{caught} of {len(rows)} caught")


if __name__ == "__main__":
    main()
