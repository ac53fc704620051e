"""`occvla prepare`: write a prepared split from nuScenes + Occ3D + NuScenes-QA (real or synthetic).

    occvla prepare --nuscenes DIR --version v1.0-trainval --occ3d DIR --qa DIR --split train --out PREP
    occvla prepare --synthetic WORLD --split val --out PREP_VAL --tokenizer-from PREP_TRAIN/tokenizer
    occvla prepare ... --omnidrive DIR   (OmniDrive-nuScenes texts, the paper's stage-1 data)
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from occvla.constants import FUTURE_STEPS
from occvla.data.errors import DataFormatError, OutOfSpaceError
from occvla.data.prepare import SPLITS, PrepareConfig, PrepareSources, prepare_split


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--synthetic", type=Path, help="a world written by `occvla synth --out DIR` (sets the sources)")
    parser.add_argument("--nuscenes", type=Path, help="nuScenes dataroot (holds v1.0-*/ and samples/)")
    parser.add_argument("--version", help="nuScenes table version, e.g. v1.0-trainval, v1.0-mini, v1.0-synth")
    parser.add_argument("--occ3d", type=Path, help="Occ3D-nuScenes root (holds gts/ and annotations.json)")
    parser.add_argument("--qa", type=Path, help="folder with NuScenes_{train,val}_questions.json (optional)")
    parser.add_argument("--lanes", type=Path, help="lane map JSON (synthetic worlds: synth_lanes.json)")
    parser.add_argument("--omnidrive", type=Path,
                        help="OmniDrive-nuScenes folder (holds desc/ vqa/ conv/<split>/<sample_token>.json; "
                             "synthetic worlds: WORLD/omnidrive): adds the omni_desc / omni_vqa / omni_conv text "
                             "tasks (optional; also with --synthetic)")
    parser.add_argument("--cot-from", type=Path,
                        help="`occvla annotate`'s annotations JSONL: the CoT targets are its chains where one is "
                             "chosen (unflagged, or accepted / edited in `occvla review`), the template elsewhere; "
                             "summary.json counts each source")
    parser.add_argument("--split", required=True, choices=SPLITS)
    parser.add_argument("--out", required=True, type=Path, help="the prepared split directory to create")
    parser.add_argument("--tokenizer-from", type=Path,
                        help="reuse this tokenizer directory (e.g. the train split's) instead of building one")
    parser.add_argument("--skip-bad", action="store_true", help="skip bad frames and list them in summary.json")
    parser.add_argument("--no-verify-images", action="store_true", help="do not decode every image once")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--workers", type=int, default=1, help="processes preparing scenes; the output does not depend on it")
    parser.add_argument("--min-future-steps", type=int, default=FUTURE_STEPS,
                        help=f"future key frames (1-{FUTURE_STEPS}) a frame needs for a meta-action label, i.e. to "
                             "train the CoT and the planner and to score meta-action accuracy (default: all "
                             f"{FUTURE_STEPS}); every key frame is prepared whatever N and scored for QA, occupancy and "
                             f"UniAD-convention planning; ST-P3 / VAD planning scores frames with all {FUTURE_STEPS} "
                             "waypoints")


def _sources(args: argparse.Namespace) -> PrepareSources:
    if args.synthetic is not None:
        if any(v is not None for v in (args.nuscenes, args.version, args.occ3d, args.qa)):
            raise ValueError("--synthetic sets the sources: do not combine it with --nuscenes/--version/--occ3d/--qa")
        return PrepareSources.synthetic(args.synthetic)
    missing = [flag for flag, v in (("--nuscenes", args.nuscenes), ("--version", args.version), ("--occ3d", args.occ3d)) if v is None]
    if missing:
        raise ValueError(f"give --synthetic DIR, or all of --nuscenes --version --occ3d (missing {' '.join(missing)})")
    return PrepareSources(args.nuscenes, args.version, args.occ3d, args.qa, args.lanes)


def run(args: argparse.Namespace) -> int:
    try:
        sources = _sources(args)
        if args.omnidrive is not None:
            sources = replace(sources, omnidrive_root=args.omnidrive)
        if args.cot_from is not None:
            sources = replace(sources, cot_from=args.cot_from)
        config = PrepareConfig(skip_bad=args.skip_bad, verify_images=not args.no_verify_images, workers=args.workers,
                               min_future_steps=args.min_future_steps)
        summary = prepare_split(sources, args.split, args.out, config, tokenizer_from=args.tokenizer_from,
                                overwrite=args.overwrite, progress=True)
    except (DataFormatError, OutOfSpaceError, ValueError, FileExistsError) as exc:
        print(f"occvla prepare: error: {exc}", file=sys.stderr)
        return 2
    brief = {k: v for k, v in summary.items() if k != "skipped"}
    print(json.dumps(brief, indent=2))
    sets = summary["frame_sets"]
    print(f"wrote {args.out} ({summary['num_frames']} frames, {summary['num_skipped']} skipped): "
          f"QA / occupancy {sets['qa_and_occupancy']} ({sets['qa_with_questions']} with questions), "
          f"planning L2 / collision {sets['planning_l2_collision']}, "
          f"meta action {sets['meta_action_and_planner_training']}, "
          f"padded history {summary['frames_with_padded_history']}")
    return 0
