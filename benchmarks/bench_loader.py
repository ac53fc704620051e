"""Loader throughput from a prepared split: samples/s through a DataLoader with 2 workers at the
tiny config (112 px, (100, 100, 8) occupancy grid, CoT text), and bytes per frame on disk.

    python benchmarks/bench_loader.py --split PREP [--workers 2] [--batch-size 8] [--batches 100]
    python benchmarks/bench_loader.py            # synthesises and prepares a 4 x 40-frame world first

Target (issue 2): >= 300 samples/s with 2 workers at 112 px on the project's 2-core machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader, RandomSampler

from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import TextTask
from occvla.data.records import read_index, read_record
from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer

WARMUP_BATCHES = 5
BENCH_SCENES, BENCH_FRAMES = 4, 40  # the synthetic split made when no --split is given


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def bytes_per_frame(split_dir: Path) -> dict[str, float]:
    index = read_index(split_dir)
    n = len(index.entries)
    source = 0
    for entry in index.entries:
        record = read_record(split_dir, entry.sample_token)
        source += sum((Path(index.nuscenes_dataroot) / c.path).stat().st_size for c in record.cameras)
        source += (Path(index.occ3d_root) / record.occ_path).stat().st_size
    return {"split_records": _dir_bytes(split_dir / "frames") / n, "images_and_occupancy": source / n}


def throughput(dataset: DrivingDataset, workers: int, batch_size: int, batches: int) -> tuple[float, float]:
    """(samples/s wall clock, CPU seconds per sample of this process). With 0 workers the CPU time
    is the whole cost of a sample, a number that a busy shared machine does not distort."""
    # One long epoch drawn with replacement: a micro split has few items, and restarting an epoch
    # every few batches would time the DataLoader's ramp-up instead of the loading.
    sampler = RandomSampler(dataset, replacement=True, num_samples=(batches + WARMUP_BATCHES) * batch_size,
                            generator=torch.Generator().manual_seed(0))
    loader = DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                        collate_fn=dataset.collate_fn)
    seen, start, cpu_start = 0, None, None
    for done, batch in enumerate(loader, start=1):
        if done == WARMUP_BATCHES:
            start, cpu_start = time.perf_counter(), time.process_time()
        elif done > WARMUP_BATCHES:
            seen += batch.batch_size
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return seen / wall, cpu / seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", type=Path, help="a prepared split (default: synthesise one in a temp dir)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        if args.split is None:
            args.split = _synthetic_split(Path(tmp))
        _run(args)


def _synthetic_split(root: Path) -> Path:
    from occvla.data.prepare import PrepareSources, prepare_split
    from occvla.sim.synth import SynthConfig, synthesize

    synthesize(SynthConfig(out=root / "world", scenes=BENCH_SCENES, frames_per_scene=BENCH_FRAMES, image_size=112,
                           seed=0, workers=2), progress=False)
    prepare_split(PrepareSources.synthetic(root / "world"), "train", root / "train")
    return root / "train"


def _run(args: argparse.Namespace) -> None:
    tokenizer = load_tokenizer(args.split / TOKENIZER_DIRNAME)
    print(f"split {args.split}; tiny config: 112 px, grid 100x100x8, CoT text, batch {args.batch_size}")
    for cache_mib, label in ((0, "cold (frame cache off)"), (DatasetConfig().frame_cache_mib, "frame cache on")):
        dataset = DrivingDataset(args.split, DatasetConfig.tiny(tasks=(TextTask.COT,), frame_cache_mib=cache_mib), tokenizer)
        rate, cpu = throughput(dataset, 0, args.batch_size, args.batches)
        print(f"{label}: 0 workers {rate:.0f} samples/s wall; {cpu * 1e3:.2f} ms CPU per sample "
              f"= {1 / cpu:.0f} samples/s per free core")
        rate, _ = throughput(dataset, args.workers, args.batch_size, args.batches)
        print(f"{label}: {args.workers} workers {rate:.0f} samples/s wall")
    for name, value in bytes_per_frame(args.split).items():
        print(f"bytes per frame, {name}: {value / 1024:.1f} KiB")


if __name__ == "__main__":
    main()
