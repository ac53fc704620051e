"""`occvla pdm-score --predictions PRED.jsonl --dataroot WORLD_OR_NUSCENES [--version V --occ3d DIR]
--split val --out DIR`: NAVSIM-style PDMS and EPDMS (non-reactive; EP normalised by the expert) of every
predicted frame of `occvla eval`'s predictions.jsonl (occvla.drive.prediction_scores). DIR gets
frames.jsonl (one line per scored frame), summary.json and summary.md, the folder swapped in whole.

WORLD_OR_NUSCENES: a synthetic world (`occvla synth --out`; its tables, map and split are found in
it), or a nuScenes dataroot with --version (v1.0-trainval, v1.0-mini) and --occ3d (the split's scenes
come from its annotations.json, as for `occvla prepare`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from occvla.atomic_write import dir_swapped_in
from occvla.data.errors import DataFormatError
from occvla.data.nuscenes_source import open_nuscenes
from occvla.data.occ3d import load_scene_split
from occvla.data.prepare_config import SPLITS, PrepareSources
from occvla.drive.nuscenes_scene import NuScenesScenes
from occvla.drive.prediction_scores import (
    check_tokens,
    frame_record,
    read_predictions,
    score_predictions,
    summary,
    summary_markdown,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--predictions", type=Path, required=True, help="predictions.jsonl written by occvla eval")
    parser.add_argument("--dataroot", type=Path, required=True, help="a synthetic world, or a nuScenes dataroot")
    parser.add_argument("--version", default=None, help="nuScenes version folder (a real nuScenes dataroot only)")
    parser.add_argument("--occ3d", type=Path, default=None, help="Occ3D root with annotations.json (real nuScenes only)")
    parser.add_argument("--split", choices=SPLITS, default="val")
    parser.add_argument("--out", type=Path, required=True)


def _sources(args: argparse.Namespace) -> tuple[Path, str, Path]:
    if (args.dataroot / "synth_meta.json").is_file():
        if args.version is not None or args.occ3d is not None:
            raise ValueError("a synthetic world names its own tables and split: do not give --version or --occ3d")
        s = PrepareSources.synthetic(args.dataroot)
        return s.nuscenes_dataroot, s.nuscenes_version, s.occ3d_root
    if args.version is None or args.occ3d is None:
        raise ValueError(f"{args.dataroot} is not a synthetic world: give --version and --occ3d for a nuScenes dataroot")
    return args.dataroot, args.version, args.occ3d


def run(args: argparse.Namespace) -> int:
    try:
        dataroot, version, occ3d = _sources(args)
        predictions = read_predictions(args.predictions)
        scenes = NuScenesScenes(open_nuscenes(dataroot, version), dataroot)
        check_tokens(predictions, scenes, set(load_scene_split(occ3d, args.split)), args.predictions)
        t0 = time.perf_counter()
        scores, unscored = score_predictions(predictions, scenes)
        seconds = time.perf_counter() - t0
    except (ValueError, DataFormatError, FileNotFoundError) as err:
        print(f"occvla pdm-score: error: {err}", file=sys.stderr)
        return 2
    if not scores:
        print(f"occvla pdm-score: error: none of the {unscored} predicted frames has a full 3 s future", file=sys.stderr)
        return 2
    table = summary(scores)
    header = (f"{args.predictions} on {args.dataroot} ({args.split}): {len(scores)} frames scored, {unscored} without a "
              f"full 3 s future not scored; {seconds:.1f} s. TLC is 1 throughout (no light state in nuScenes records). "
              "EP is normalised by the expert (privileged, rule-based). The human filter applies to the prediction and "
              "the expert, not to the logged ego's own row. NAVSIM-style on these inputs, not a NAVSIM leaderboard number.")
    with dir_swapped_in(args.out) as tmp:
        (tmp / "frames.jsonl").write_text("".join(json.dumps(frame_record(s)) + "\n" for s in scores))
        (tmp / "summary.json").write_text(json.dumps({"header": header, "frames": len(scores), "unscored": unscored,
                                                      **table}, indent=1) + "\n")
        (tmp / "summary.md").write_text(summary_markdown(table, header) + "\n")
    print(json.dumps({"frames": len(scores), "unscored": unscored, "pdms": table["pdms"]["prediction"]["PDMS"],
                      "epdms": table["epdms"]["prediction"]["EPDMS"]}))
    return 0
