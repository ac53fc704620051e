"""Is a refactor behaviour-preserving? Run the demo at a baseline commit and on this working tree, compare bits.

    python benchmarks/bit_identity.py --baseline REV [--work DIR] [--keep]
    python benchmarks/bit_identity.py --baseline-run DIR [--work DIR]   # reuse a finished baseline demo
    ... --tree-demo-args=--no-base   # this tree's demo with these flags (the demo starts from the shipped
                                     # base since issue 13; the comparison with older commits needs --no-base)

Both runs use the same venv, one thread (OMP/MKL_NUM_THREADS=1, torch's intra-op threads follow), the
demo's defaults (its fixed seed) and one synth worker. The baseline is a `git worktree` of REV imported
through PYTHONPATH=<worktree>/src, ahead of the editable install, so each run executes its own code.

Compared, byte for byte after parsing (floats as Python reads them, i.e. exactly):
  eval/metrics.json                       every key except wall/CPU times (the demo folder's path,
                                          different for the two runs, is replaced by <demo>);
  stage1/metrics.jsonl, stage2/metrics.jsonl  every training and validation row, times and throughput
                                          left out (they are clocks, not behaviour).
Prints one line per compared file and `BIT-IDENTICAL` or the first differences; exits 1 on a difference.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# Keys that measure clocks: they differ between any two runs of the same code.
CLOCK_KEYS = ("seconds", "_s", "time", "per_s", "throughput", "elapsed", "wall", "cpu", "date")
COMPARED = ("eval/metrics.json", "stage1/metrics.jsonl", "stage2/metrics.jsonl")


def _is_clock(key: str) -> bool:
    k = key.lower()
    return any(k.endswith(c) or c in k.split("_") or k.startswith(c) for c in CLOCK_KEYS)


def _strip_clocks(value, root: str):
    """Clock fields dropped; the demo folder's own path (which differs between the two runs) named <demo>."""
    if isinstance(value, dict):
        return {k: _strip_clocks(v, root) for k, v in value.items() if not _is_clock(k)}
    if isinstance(value, list):
        return [_strip_clocks(v, root) for v in value]
    if isinstance(value, str):
        return value.replace(root, "<demo>")
    return value


def _load(demo: Path, name: str):
    path, root = demo / name, str(demo)
    if path.suffix == ".jsonl":
        return [_strip_clocks(json.loads(line), root) for line in path.read_text().splitlines() if line.strip()]
    return _strip_clocks(json.loads(path.read_text()), root)


def _differences(a, b, where: str = "") -> list[str]:
    if type(a) is not type(b):
        return [f"{where}: {a!r} != {b!r}"]
    if isinstance(a, dict):
        out = [f"{where}.{k}: only in {'baseline' if k in a else 'tree'}" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            out += _differences(a[k], b[k], f"{where}.{k}")
        return out
    if isinstance(a, list):
        out = [f"{where}: {len(a)} vs {len(b)} entries"] if len(a) != len(b) else []
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            out += _differences(x, y, f"{where}[{i}]")
        return out
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


def run_demo(src: Path, out: Path, extra: list[str] | None = None) -> None:
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONHASHSEED="0", CUBLAS_WORKSPACE_CONFIG=":4096:8")
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(key, None)
    log = out.with_suffix(".log")
    with open(log, "w") as handle:
        done = subprocess.run([sys.executable, "-c", "import sys; from occvla.cli import main; sys.exit(main())",
                               "demo", "--out", str(out), "--workers", "1", "--overwrite", *(extra or [])],
                              env=env, stdout=handle, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        sys.exit(f"bit_identity: the demo from {src} failed (exit {done.returncode}); see {log}")


def compare(baseline: Path, tree: Path) -> list[str]:
    problems = []
    for name in COMPARED:
        diffs = _differences(_load(baseline, name), _load(tree, name), name)
        print(f"{name}: {'identical' if not diffs else f'{len(diffs)} differences'}")
        problems += diffs
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--baseline", help="git revision whose behaviour is the reference")
    source.add_argument("--baseline-run", type=Path,
                        help="a demo folder an earlier run of this script made at the baseline (it is not rerun)")
    parser.add_argument("--work", type=Path, default=None, help="where the two demos run (default: a temp dir)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    parser.add_argument("--tree-demo-args", default="", help="extra `occvla demo` flags for this tree's run")
    args = parser.parse_args()
    tree_args = shlex.split(args.tree_demo_args)
    work = args.work or Path(tempfile.mkdtemp(prefix="occvla-bit-identity-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.baseline_run is not None:
        print(f"this tree -> {work / 'tree'}", flush=True)
        run_demo(REPO / "src", work / "tree", tree_args)
        problems = compare(args.baseline_run, work / "tree")
        return _verdict(problems)
    worktree = work / "baseline-tree"
    if worktree.exists():
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO, check=False)
    subprocess.run(["git", "worktree", "add", "--detach", str(worktree), args.baseline], cwd=REPO, check=True,
                   capture_output=True)
    try:
        shared = REPO.parent / "shared"
        if shared.is_dir() and not (work / "shared").exists():
            (work / "shared").symlink_to(shared)
        print(f"baseline {args.baseline} -> {work / 'baseline'}", flush=True)
        run_demo(worktree / "src", work / "baseline")
        print(f"this tree -> {work / 'tree'}", flush=True)
        run_demo(REPO / "src", work / "tree", tree_args)
        problems = compare(work / "baseline", work / "tree")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO, check=False)
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return _verdict(problems)


def _verdict(problems: list[str]) -> int:
    if problems:
        print("DIFFERENT:\n  " + "\n  ".join(problems[:40]))
        return 1
    print("BIT-IDENTICAL: demo eval/metrics.json and the stage-1 and stage-2 loss curves")
    return 0


if __name__ == "__main__":
    sys.exit(main())
