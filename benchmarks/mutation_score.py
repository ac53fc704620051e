"""Mutation score of the critical modules, measured with cosmic-ray (prints numbers; not a test, not CI).

    pip install -e '.[dev]'      # cosmic-ray
    python benchmarks/mutation_score.py [--modules labeller checkpoint ...] [--work DIR] [--report-only]

What is mutated and which tests judge it is `[tool.cosmic-ray]` in pyproject.toml: per module its
source file(s) and the test files that cover it (a per-module selection keeps a mutant's test run to
seconds); the operators left out (`exclude-operators`, regular expressions on cosmic-ray's operator
names) and why are commented there.

Per module, in `--work/<module>/` (resumable: a rerun continues the pending mutants):
  main/       a copy of this working tree (git's tracked and untracked-not-ignored files) that cosmic-ray
              mutates in place, one mutant at a time; beside it a link to ../shared (the test data)
  cosmic-ray.toml, session.sqlite
The copy is imported through PYTHONPATH=main/src, ahead of the editable install, so the tests, and
every process they start (torchrun, the CLI), run the mutant; this working tree is never touched.
Mutants of excluded operators are deleted from the session before it runs, so cosmic-ray's own report
(`cr-report`, saved as results/mutation/<module>.txt) counts exactly the mutants that ran.

After adding tests, `--retest-survivors` runs the survivors again against the current test files.

Score = killed / (killed + survived). A mutant whose tests time out (timeout: `timeout-factor` x the
unmutated run, at least `min-timeout-s`) counts as killed, as cosmic-ray counts it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import random
import re
import shlex
import shutil
import sqlite3
import subprocess
import sys
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results" / "mutation"
BIN = Path(sys.executable).parent


def _settings() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["cosmic-ray"]


def _copy_tree(dest: Path, rev: str | None) -> None:
    if rev is not None:  # a commit's files, untouched by whatever the working tree holds meanwhile
        archive = subprocess.run(["git", "archive", "--format=tar", rev], cwd=REPO, check=True, capture_output=True)
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
        _link_shared(dest)
        return
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for name in filter(None, files):
        src = REPO / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    _link_shared(dest)


def _link_shared(dest: Path) -> None:
    shared = REPO.parent / "shared"
    if shared.is_dir() and not (dest.parent / "shared").exists():
        (dest.parent / "shared").symlink_to(shared)


def _env(tree: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(tree / "src"), OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    env.pop("RANK", None)
    env.pop("WORLD_SIZE", None)
    return env


def _test_command(spec: dict) -> list[str]:
    # -x: a killed mutant stops at its first failing test
    return [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider",
            *spec.get("pytest-args", []), *spec["tests"]]


def _prune(session: Path, exclude: list[str]) -> int:
    """Delete the jobs of excluded operators and those cr-filter-pragma marked skipped."""
    pattern = re.compile("|".join(f"(?:{e})" for e in exclude)) if exclude else None
    with sqlite3.connect(session) as db:
        specs = db.execute("SELECT job_id, operator_name FROM mutation_specs").fetchall()
        drop = {job for job, op in specs if pattern is not None and pattern.match(op)}
        drop |= {job for (job,) in db.execute("SELECT job_id FROM work_results WHERE worker_outcome = 'SKIPPED'")}
        for table in ("work_results", "mutation_specs", "work_items"):
            db.executemany(f"DELETE FROM {table} WHERE job_id = ?", [(job,) for job in drop])
    return len(drop)


def _sample(session: Path, size: int, seed: int) -> int:
    """Keep a seeded random `size` of the session's mutants (all if fewer); returns how many there were.

    For a module whose every mutant would take hours on this machine: the score is then measured on a
    uniform sample, and reported with the sample size beside the total."""
    with sqlite3.connect(session) as db:
        jobs = sorted(job for (job,) in db.execute("SELECT job_id FROM work_items"))
        if len(jobs) > size:
            keep = set(random.Random(seed).sample(jobs, size))
            drop = [(job,) for job in jobs if job not in keep]
            for table in ("work_results", "mutation_specs", "work_items"):
                db.executemany(f"DELETE FROM {table} WHERE job_id = ?", drop)
    return len(jobs)


def _counts(session: Path) -> dict[str, int]:
    with sqlite3.connect(session) as db:
        total = db.execute("SELECT COUNT(*) FROM work_items").fetchone()[0]
        rows = db.execute("SELECT test_outcome, COUNT(*) FROM work_results GROUP BY test_outcome").fetchall()
    counts = {"total": total, "killed": 0, "survived": 0, "incompetent": 0}
    for outcome, n in rows:
        counts[str(outcome).lower()] = n
    counts["pending"] = total - counts["killed"] - counts["survived"] - counts["incompetent"]
    return counts


def _file_at(rev: str | None, name: str) -> bytes:
    if rev is None:
        return (REPO / name).read_bytes()
    return subprocess.run(["git", "show", f"{rev}:{name}"], cwd=REPO, check=True, capture_output=True).stdout


def _retest_survivors(name: str, spec: dict, tree: Path, session: Path, env: dict[str, str],
                      rev: str | None) -> None:
    """After tests were added: bring the module's test files (and the README, pyproject) into the copy,
    check that they pass on the unmutated copy, and mark the surviving mutants pending again. The source
    stays as the session was made from (the mutants' positions refer to it)."""
    files = {t.split("::")[0] for t in spec["tests"]}  # a test may be named by its node id
    helpers = {str(p.relative_to(REPO)) for t in files for p in (REPO / t).parent.glob("*.py")
               if not p.name.startswith("test_")}  # conftest.py, runs.py, ...
    for name_ in (*files, *helpers, "README.md", "pyproject.toml", "tests/conftest.py"):
        (tree / name_).write_bytes(_file_at(rev, name_))
    baseline = subprocess.run(_test_command(spec), cwd=tree, env=env, capture_output=True, text=True)
    if baseline.returncode != 0:
        raise SystemExit(f"{name}: the updated tests fail on the unmutated copy:\n{baseline.stdout[-3000:]}")
    with sqlite3.connect(session) as db:
        n = db.execute("DELETE FROM work_results WHERE test_outcome = 'SURVIVED'").rowcount
    print(f"{name}: {n} survivors to test again", flush=True)


def run_module(name: str, spec: dict, settings: dict, work: Path, report_only: bool, init_only: bool,
               retest: bool, rev: str | None = None, sample: int | None = None, sample_seed: int = 0) -> dict:
    module_dir = work / name
    tree, config, session = module_dir / "main", module_dir / "cosmic-ray.toml", module_dir / "session.sqlite"
    env = _env(tree)
    if retest and session.is_file():
        _retest_survivors(name, spec, tree, session, env, rev)
    if not report_only:
        if not session.is_file():
            shutil.rmtree(module_dir, ignore_errors=True)
            tree.mkdir(parents=True)
            _copy_tree(tree, rev)
            t0 = time.perf_counter()
            baseline = subprocess.run(_test_command(spec), cwd=tree, env=env, capture_output=True, text=True)
            seconds = time.perf_counter() - t0
            if baseline.returncode != 0:
                raise SystemExit(f"{name}: the unmutated tests fail:\n{baseline.stdout[-3000:]}")
            timeout = max(settings["min-timeout-s"], settings["timeout-factor"] * seconds)
            config.write_text(
                "[cosmic-ray]\n"
                f"module-path = {json.dumps(spec['paths'])}\n"
                f"timeout = {timeout:.0f}\n"
                "excluded-modules = []\n"
                f"test-command = {json.dumps(' '.join(shlex.quote(a) for a in _test_command(spec)))}\n"
                "[cosmic-ray.distributor]\nname = \"local\"\n"
            )
            subprocess.run([BIN / "cosmic-ray", "init", config, session], cwd=tree, env=env, check=True)
            subprocess.run([BIN / "cr-filter-pragma", session], cwd=tree, env=env, check=True)
            dropped = _prune(session, settings.get("exclude-operators", []))
            all_mutants = _counts(session)["total"]
            if sample is not None:
                _sample(session, sample, sample_seed)
            (module_dir / "sampled_from.txt").write_text(f"{all_mutants}\n")
            print(f"{name}: baseline {seconds:.1f} s, timeout {timeout:.0f} s; {_counts(session)['total']} mutants "
                  f"({dropped} of excluded operators or pragma lines dropped)", flush=True)
        if not init_only:
            subprocess.run([BIN / "cosmic-ray", "exec", config, session], cwd=tree, env=env, check=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = subprocess.run([BIN / "cr-report", "--show-diff", "--surviving-only", session], cwd=tree, env=env,
                            check=True, capture_output=True, text=True).stdout
    (RESULTS / f"{name}.txt").write_text(report)
    counts = _counts(session)
    sampled_from = module_dir / "sampled_from.txt"
    counts["mutants_in_module"] = int(sampled_from.read_text()) if sampled_from.is_file() else counts["total"]
    counts["source"] = rev or "working tree"
    run = counts["killed"] + counts["survived"]
    counts["score_pct"] = round(100 * counts["killed"] / run, 1) if run else None
    counts["date"] = datetime.date.fromtimestamp(session.stat().st_mtime).isoformat()
    return counts


def main() -> None:
    settings = _settings()
    modules = settings["modules"]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modules", nargs="+", choices=sorted(modules), default=sorted(modules))
    parser.add_argument("--work", type=Path, default=Path("/tmp/occvla-mutation"))
    parser.add_argument("--report-only", action="store_true", help="print the sessions' scores, run nothing")
    parser.add_argument("--init-only", action="store_true", help="make the sessions (count the mutants), run none")
    parser.add_argument("--retest-survivors", action="store_true",
                        help="after adding tests: run the surviving mutants again against the current test files")
    parser.add_argument("--rev", default=None,
                        help="mutate this commit's files (git archive) instead of the working tree's")
    parser.add_argument("--sample", type=int, default=None,
                        help="a new session keeps a seeded random sample of this many mutants")
    parser.add_argument("--sample-seed", type=int, default=0)
    args = parser.parse_args()
    summary_file = RESULTS / "summary.json"
    for name in args.modules:
        counts = run_module(name, modules[name], settings, args.work, args.report_only, args.init_only,
                            args.retest_survivors, args.rev, args.sample, args.sample_seed)
        # read just before writing: another instance may be running other modules
        summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
        summary[name] = counts
        summary_file.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    print(f"{'module':<22} {'in module':>9} {'run':>5} {'killed':>6} {'survived':>8} {'pending':>7} {'score':>6}  date")
    for name in sorted(summary):
        c = summary[name]
        score = "-" if c["score_pct"] is None else f"{c['score_pct']:.1f}%"
        print(f"{name:<22} {c.get('mutants_in_module', c['total']):>9} {c['total']:>5} {c['killed']:>6} {c['survived']:>8} {c['pending']:>7} {score:>6}  {c['date']}")


if __name__ == "__main__":
    main()
