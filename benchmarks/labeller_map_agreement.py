"""Direction labels vs the synthetic world's true intent: the HD-map rule against the trajectory rule.

Writes a synthetic world (its lane map in the map-expansion format, maps/expansion/<location>.json),
prepares both splits twice — with the map (`PrepareConfig.use_hd_map`, the default) and with the
trajectory rule alone (no map, no synth_lanes.json: what real nuScenes got before the map was read) —
and prints, per true direction class, how many labelled frames each rule gets right, and where the
map rule's directions came from (summary.json `meta_direction_source`).

    .venv/bin/python benchmarks/labeller_map_agreement.py --scenes 24 --frames 40 --seed 7
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from dataclasses import replace
from pathlib import Path

from occvla.core.meta_action import DirectionAction
from occvla.data.prepare import SPLITS, PrepareConfig, PrepareSources, prepare_split
from occvla.data.records import read_index, read_record
from occvla.sim.synth import SynthConfig, synthesize


def truth_by_token(world: Path) -> dict[str, str]:
    rows = [json.loads(line) for line in (world / "synth_truth.jsonl").read_text().splitlines()]
    return {r["sample_token"]: r["direction_intent"] for r in rows}


def labelled_directions(split_dir: Path) -> dict[str, str]:
    out = {}
    for entry in read_index(split_dir).entries:
        record = read_record(split_dir, entry.sample_token)
        if record.meta_action is not None:
            out[entry.sample_token] = record.meta_action.direction.text
    return out


def measure(world: Path, work: Path) -> dict:
    """{rule: {"hits": Counter, "totals": Counter, "sources": Counter}} over both splits."""
    truth = truth_by_token(world)
    synthetic = PrepareSources.synthetic(world)
    rules = {"map": (synthetic, PrepareConfig(verify_images=False)),
             "trajectory": (replace(synthetic, lanes_path=None), PrepareConfig(verify_images=False, use_hd_map=False))}
    result = {}
    for rule, (sources, config) in rules.items():
        hits, totals, source_counts = Counter(), Counter(), Counter()
        for split in SPLITS:
            out = work / f"{rule}_{split}"
            summary = prepare_split(sources, split, out, config)
            source_counts.update(summary["meta_direction_source"])
            for token, got in labelled_directions(out).items():
                totals[truth[token]] += 1
                hits[truth[token]] += got == truth[token]
        result[rule] = {"hits": hits, "totals": totals, "sources": source_counts}
    return result


def table(result: dict) -> str:
    lines = ["| true direction | frames | HD-map rule | trajectory rule |", "|---|---|---|---|"]
    totals = result["map"]["totals"]
    for d in DirectionAction:
        n = totals[d.text]
        if n:
            cells = [f"{result[r]['hits'][d.text]}/{n} ({100 * result[r]['hits'][d.text] / n:.1f} %)"
                     for r in ("map", "trajectory")]
            lines.append(f"| {d.text} | {n} | {cells[0]} | {cells[1]} |")
    n = sum(totals.values())
    overall = [f"{100 * sum(result[r]['hits'].values()) / n:.1f} %" for r in ("map", "trajectory")]
    lines.append(f"| all | {n} | {overall[0]} | {overall[1]} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=24)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        world = Path(tmp) / "world"
        synthesize(SynthConfig(out=world, scenes=args.scenes, frames_per_scene=args.frames, image_size=32,
                               seed=args.seed, workers=args.workers), progress=False)
        result = measure(world, Path(tmp))
    print(f"world: {args.scenes} scenes x {args.frames} key frames, seed {args.seed}")
    print(table(result))
    print("map rule's direction source:", dict(result["map"]["sources"]))


if __name__ == "__main__":
    main()
