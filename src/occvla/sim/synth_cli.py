"""`occvla synth --out DIR`: write a synthetic world (see occvla.sim.synth)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from occvla.sim.synth import SynthConfig, synthesize


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output directory (must not exist unless --overwrite)")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--frames-per-scene", type=int, default=40, help="key frames per scene (2 Hz; 40 = 20 s)")
    parser.add_argument("--image-size", default="112",
                        help="camera images: a square side in pixels (112) or WIDTHxHEIGHT (nuScenes: 1600x900)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="processes; the output does not depend on it")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="fraction of scenes in the val split")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.add_argument("--world-version", type=int, default=1, choices=(1, 2),
                        help="1: the rule ego (the default, so older worlds and tests stay comparable); 2: the causal "
                             "world whose ego reacts only to what the cameras show (lights, signs, leads, "
                             "pedestrians), the shipped base's and the demo's")
    parser.add_argument("--no-progress", action="store_true")


def parse_image_size(text: str) -> int | tuple[int, int]:
    """"112" -> 112 (square); "1600x900" -> (1600, 900) (width, height)."""
    parts = str(text).lower().split("x")
    if len(parts) in (1, 2) and all(p.strip().isdigit() for p in parts):
        values = tuple(int(p) for p in parts)
        return values[0] if len(values) == 1 else values
    raise ValueError(f"image_size must be N or WIDTHxHEIGHT (e.g. 112 or 1600x900), got {text!r}")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = SynthConfig(
            out=args.out, scenes=args.scenes, frames_per_scene=args.frames_per_scene,
            image_size=parse_image_size(args.image_size),
            seed=args.seed, workers=args.workers, val_fraction=args.val_fraction, overwrite=args.overwrite,
            world_version=args.world_version,
        )
        meta = synthesize(cfg, progress=not args.no_progress)
    except (ValueError, FileExistsError) as err:
        print(f"occvla synth: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(meta["counts"]))
    return 0
