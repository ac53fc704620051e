"""`occvla viz --split PREP --frame <sample_token|index> --out DIR`: a prepared frame's 6 views
tiled (`<token>_views.png`) and a BEV of its occupancy with the ego history, future and meta
action (`<token>_bev.png`).

`--rerun FILE.rrd` (with --frame, or --scene NAME for all its key frames on the scene's time line)
writes a Rerun recording instead of or beside the PNGs (occvla.viz.rerun_split; open it with
`rerun FILE.rrd`); it needs the optional rerun-sdk (`pip install 'occvla[rerun]'`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a display
import matplotlib.pyplot as plt  # noqa: E402
from PIL import Image  # noqa: E402

from occvla.atomic_write import hidden_temp, write_file_atomic  # noqa: E402
from occvla.data.errors import DataFormatError  # noqa: E402
from occvla.data.images import read_rgb  # noqa: E402
from occvla.data.occ3d import load_occ3d_label  # noqa: E402
from occvla.data.records import FrameRecord, SplitIndex, read_index, read_record  # noqa: E402
from occvla.output_dir import inside  # noqa: E402
from occvla.viz.frame_bev import draw_frame_bev  # noqa: E402
from occvla.viz.views import tile_views  # noqa: E402

BEV_FIGSIZE_IN = (7.0, 7.0)
DPI = 120


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", required=True, type=Path, help="a prepared split directory")
    parser.add_argument("--frame", help="sample token, or an index in [0, frames in the split)")
    parser.add_argument("--scene", help="a scene name of the split: every key frame of it (--rerun only)")
    parser.add_argument("--out", type=Path, help="folder for the PNGs")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                        help="write a Rerun recording of the frame or scene (needs the rerun extra)")


def _check_arguments(args: argparse.Namespace) -> None:
    if (args.frame is None) == (args.scene is None):
        raise ValueError("give one of --frame ID or --scene NAME")
    if args.scene is not None and args.rerun is None:
        raise ValueError("--scene writes a recording: it needs --rerun FILE.rrd (the PNGs are per --frame)")
    if args.out is None and args.rerun is None:
        raise ValueError("nothing to write: give --out DIR (PNGs) and / or --rerun FILE.rrd")
    if args.rerun is not None:
        from occvla.viz.rerun_recording import check_rrd_path, import_rerun

        check_rrd_path(args.rerun)
        import_rerun()


def resolve_frame(index: SplitIndex, frame: str) -> str:
    tokens = [e.sample_token for e in index.entries]
    if frame in tokens:
        return frame
    # Digits only: "-1" would be Python's last frame, outside the range the message gives.
    if frame.isascii() and frame.isdecimal() and int(frame) < len(tokens):
        return tokens[int(frame)]
    raise ValueError(f"--frame {frame!r} is neither a sample token of the split nor an index in [0, {len(tokens)})")


def _save_atomic(path: Path, write) -> None:
    write_file_atomic(path, write, tmp=hidden_temp(path, "partial", pid=False))


def render_frame(split_dir: Path, record: FrameRecord, index: SplitIndex, out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    root = Path(index.nuscenes_dataroot)
    images = []
    for camera in record.cameras:
        path = root / camera.path
        images.append(read_rgb(path, f"{record.sample_token}: camera image {path}", expected_wh=(camera.width, camera.height)))
    views_path = inside(out_dir, out_dir / f"{record.sample_token}_views.png")  # the token is data
    tiled = tile_views(images, tuple(c.name for c in record.cameras))
    _save_atomic(views_path, lambda p: Image.fromarray(tiled).save(p, format="PNG"))

    label = load_occ3d_label(Path(index.occ3d_root) / record.occ_path)
    fig, ax = plt.subplots(figsize=BEV_FIGSIZE_IN, dpi=DPI)
    draw_frame_bev(fig, ax, record, label,
                   title=f"{record.scene_name} frame {record.frame_index} ({record.sample_token[:8]})")
    fig.subplots_adjust(right=0.78)
    bev_path = inside(out_dir, out_dir / f"{record.sample_token}_bev.png")
    _save_atomic(bev_path, lambda p: fig.savefig(p, format="png"))
    plt.close(fig)
    return views_path, bev_path


def run(args: argparse.Namespace) -> int:
    paths: list[Path] = []
    try:
        _check_arguments(args)
        index = read_index(args.split)
        if args.scene is not None:
            from occvla.viz.rerun_split import scene_tokens

            tokens, name = scene_tokens(index, args.scene), args.scene
        else:
            tokens = [resolve_frame(index, args.frame)]
            name = tokens[0]
        if args.out is not None:
            paths += render_frame(args.split, read_record(args.split, tokens[0]), index, args.out)
        if args.rerun is not None:
            from occvla.viz.rerun_split import write_split_recording

            paths.append(write_split_recording(args.split, tokens, args.rerun, f"occvla viz {name}"))
    except (DataFormatError, ValueError, OSError) as exc:
        print(f"occvla viz: error: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0
