"""`occvla predict`: run a trained model on one frame -> JSON (CoT text, meta action, 6 waypoints, timing).

    occvla predict --checkpoint runs/demo/stage3 --split runs/demo/prepared/val --frame 0
    occvla predict --checkpoint RUN --images front.jpg front_left.jpg front_right.jpg back.jpg back_left.jpg \\
        back_right.jpg --ego-state ego.json --tokenizer PREP/tokenizer
    ... --occupancy --out DIR     # also DIR/labels.npz (Occ3D format) and its pictures
    ... --rerun FILE.rrd          # a Rerun recording of the frame and the prediction (--split only)

`--images` are given in the order of `occvla.constants.CAMERA_NAMES` (FRONT, FRONT_LEFT,
FRONT_RIGHT, BACK, BACK_LEFT, BACK_RIGHT); the ego-state JSON is described in occvla.eval.predict.
The JSON (schema `occvla/eval/predict_schema.json`) goes to stdout and, with --out, to
DIR/prediction.json. Exit status: 0 done; 2 refused with a message naming the cause.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from occvla.atomic_write import hidden_temp, write_text_atomic
from occvla.constants import CAMERA_NAMES
from occvla.output_dir import inside


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, help="a training run directory or checkpoint")
    parser.add_argument("--split", type=Path, help="a prepared split (with --frame)")
    parser.add_argument("--frame", help="sample token, or an index in [0, frames in --split)")
    parser.add_argument("--images", nargs=len(CAMERA_NAMES), type=Path, metavar="IMAGE",
                        help=f"6 camera images in the order {' '.join(CAMERA_NAMES)}")
    parser.add_argument("--ego-state", type=Path, help="ego-state JSON (with --images)")
    parser.add_argument("--tokenizer", type=Path, help="tokenizer directory (default: the run's, else the split's)")
    parser.add_argument("--occupancy", action="store_true", help="decode occupancy: DIR/labels.npz + pictures")
    parser.add_argument("--out", type=Path, help="folder for prediction.json (and the occupancy files)")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                        help="also write a Rerun recording of the frame and the prediction (with --split; "
                             "needs the rerun extra)")
    parser.add_argument("--device", default="cpu")


def _check_rerun(args: argparse.Namespace) -> None:
    if args.rerun is None:
        return
    if args.split is None:
        raise ValueError("--rerun needs --split PREP --frame ID: the calibrated cameras come from the prepared record")
    from occvla.viz.rerun_recording import check_rrd_path, import_rerun

    check_rrd_path(args.rerun)
    import_rerun()


def _check_inputs(args: argparse.Namespace) -> None:
    from_split = args.split is not None or args.frame is not None
    from_images = args.images is not None or args.ego_state is not None
    if from_split == from_images:
        raise ValueError("give either --split PREP --frame ID, or --images (6 files) --ego-state JSON")
    if from_split and (args.split is None or args.frame is None):
        raise ValueError("--split and --frame go together")
    if from_images and (args.images is None or args.ego_state is None):
        raise ValueError("--images and --ego-state go together")
    if args.occupancy and args.out is None:
        raise ValueError("--occupancy needs --out DIR for the labels.npz and its pictures")
    if args.out is not None:
        from occvla.eval.predict import OCC_LABELS_FILE, PREDICTION_FILE

        for name in (PREDICTION_FILE, OCC_LABELS_FILE):  # a link there must not lead the write elsewhere
            inside(args.out, args.out / name)
    if args.out is not None:  # checked before the model loads, not after it ran
        existing = next(p for p in (args.out, *args.out.parents) if p.exists())
        if not existing.is_dir():
            raise ValueError(f"--out {args.out}: {existing} exists and is not a folder")
    _check_rerun(args)


def predict_from_args(args: argparse.Namespace) -> dict:
    import numpy as np

    from occvla.data.occ3d import load_occ3d_label
    from occvla.eval.predict import (
        EgoState,
        frame_dataset,
        predict_frame,
        query_from_images,
        query_from_split,
        read_ego_state,
    )
    from occvla.eval.trained_model import load_trained_model
    from occvla.viz.viz_cli import resolve_frame

    _check_inputs(args)
    t0 = time.perf_counter()
    trained = load_trained_model(args.checkpoint, split_dir=args.split, tokenizer_dir=args.tokenizer,
                                 device=args.device)
    load_s = time.perf_counter() - t0
    gt = None
    if args.split is not None:
        dataset = frame_dataset(trained, args.split)
        token = resolve_frame(dataset.index, args.frame)
        frame = [e.sample_token for e in dataset.index.entries].index(token)
        query = query_from_split(dataset, frame)
        record = dataset.record(frame)
        source = {"kind": "split", "split": str(args.split), "sample_token": token}
        if args.occupancy:
            label = load_occ3d_label(dataset.occ3d_root / record.occ_path, ("semantics", "mask_camera"))
            gt = {"occ_XYZ": label.semantics_XYZ, "mask_XYZ": label.mask_camera_XYZ,
                  "future_T2": np.asarray(record.ego_future), "future_valid_T": np.asarray(record.future_valid),
                  "action": record.meta_action}
    else:
        ego: EgoState = read_ego_state(args.ego_state)
        images = dict(zip(CAMERA_NAMES, args.images, strict=True))
        query = query_from_images(trained, images, ego)
        source = {"kind": "images", "images": {k: str(v) for k, v in images.items()}, "ego_state": str(args.ego_state)}
    result = predict_frame(trained, query, args.occupancy, args.out, source, gt)
    result["timing"]["load_s"] = load_s
    result["timing"]["total_s"] = time.perf_counter() - t0
    return result


def run(args: argparse.Namespace) -> int:
    from occvla.data.errors import DataFormatError
    from occvla.eval.predict import PREDICTION_FILE
    from occvla.models.checkpoint import CheckpointError

    try:
        result = predict_from_args(args)
    except (DataFormatError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"occvla predict: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=1, allow_nan=False)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / PREDICTION_FILE
        write_text_atomic(path, text, tmp=hidden_temp(path, "partial", pid=False))
    if args.rerun is not None:
        from occvla.eval.eval_recording import write_predict_recording

        try:
            write_predict_recording(args.split, result, args.rerun)
        except (DataFormatError, ValueError, OSError) as exc:
            print(f"occvla predict: error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {args.rerun}", file=sys.stderr)
    print(text)
    return 0
