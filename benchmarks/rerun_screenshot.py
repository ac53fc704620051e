"""A screenshot of a Rerun recording for the README, using only this machine (no GPU). rerun-sdk's bundled
web viewer runs on 127.0.0.1 (`rerun FILE.rrd --serve-web`). Debian's Chromium opens it, not headless but
inside a virtual X server (xvfb-run), with WebGL through ANGLE on Mesa's llvmpipe. The X root window is
grabbed with ImageMagick's `import` at several moments, because on a slow CPU the viewer's first frames
are partial and its GPU process can die later.

What failed on the 2-core shared CPU (Debian 12, Mesa 22.3.6, rerun 0.47.0):
- native viewer under Xvfb on lavapipe Vulkan: the window is created but never presents a frame
  (black after 4 min; `--screenshot-to` never writes).
- native viewer `--renderer gl` (llvmpipe GL 4.5): refuses to start ("does not support drawing to
  texture format R32Float").
- `rerun --headless` plus `rerun.Viewer.take_screenshot`: every request fails with "PollError: The
  requested Wait timed out before the submission was completed".
- headless Chromium with SwiftShader, through playwright's page.screenshot: no frame in 240 s.

Needs: apt-get install -y xvfb x11-utils imagemagick mesa-vulkan-drivers libgl1-mesa-dri.

docs/rerun_frame.png was made this way (2-core shared CPU, about 5 minutes in all):

    occvla synth --out /tmp/rrworld --scenes 2 --frames-per-scene 12 --image-size 224 --seed 3 \
        --world-version 2 --workers 1 --no-progress
    occvla prepare --synthetic /tmp/rrworld --split val --out /tmp/rrprep
    occvla viz --split /tmp/rrprep --frame 3 --out /tmp/rrviz --rerun /tmp/frame.rrd
    XDG_RUNTIME_DIR=/tmp/rrshot xvfb-run -a -s "-screen 0 1600x900x24" nice -n 5 .venv/bin/python \
        benchmarks/rerun_screenshot.py /tmp/frame.rrd --out docs/rerun_frame.png \
        --grab-at-s 60 120 160 200 240 --hover-warnings

(every grab was the same by 60 s with the file's own layout; --hover-warnings found no warning icon.)

Chromium opens the viewer as an app window (`--app`: no tab strip or address bar) with `--test-type`
(no "unsupported command-line flag: --no-sandbox" banner), so the grab is the viewer alone.

--hover-warnings (needs xdotool): after the last grab, the pointer rests on each of the viewer's
orange warning triangles found in it, and each is grabbed again as hover_<n>.png with its tooltip,
which is how one reads what a view warns about when the viewer runs only in this browser.

Every grab is kept as --grabs-dir/grab_<seconds>.png. The largest grab (the most drawn; a blank
or crashed page compresses to almost nothing) is written to --out. If it is over --max-kb it is
palette-quantised until it fits.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

CHROMIUM = "/usr/bin/chromium"
# ANGLE on the system GL (Mesa llvmpipe under Xvfb). SwiftShader is much slower.
GL_FLAGS = ["--use-gl=angle", "--use-angle=gl", "--ignore-gpu-blocklist", "--enable-webgl",
            # a software frame can take longer than the GPU watchdog allows: it would kill the GPU process
            "--disable-gpu-watchdog"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).read(64)
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def start_group(cmd: list[str], log: Path) -> subprocess.Popen:
    """Start cmd in a session of its own, so stop_group ends it and every child it starts. (The `rerun`
    entry point is a Python wrapper around the real rerun_cli binary.)"""
    with log.open("w") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def stop_group(proc: subprocess.Popen) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=10)
            return
        except subprocess.TimeoutExpired:
            continue


# The viewer's warning triangle (egui's warning colour, as grabbed); a view's icon is ~10 px wide.
WARNING_RGB = (223, 119, 0)
WARNING_CELL_PX = 24


def warning_icons(png: Path) -> list[tuple[int, int]]:
    """Screen points of the small warning-coloured spots in a grab (large areas of that colour, such
    as a voxel class, are not icons)."""
    rgb = np.asarray(Image.open(png).convert("RGB"), dtype=np.int32)
    ys, xs = np.nonzero(np.abs(rgb - WARNING_RGB).max(axis=2) <= 8)
    cells: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for x, y in zip(xs.tolist(), ys.tolist(), strict=True):
        cells.setdefault((x // WARNING_CELL_PX, y // WARNING_CELL_PX), []).append((x, y))
    spots: list[tuple[int, int]] = []
    for pts in cells.values():
        x, y = int(np.mean([x for x, _ in pts])), int(np.mean([y for _, y in pts]))
        if 3 <= len(pts) <= 80 and all(abs(x - sx) + abs(y - sy) > WARNING_CELL_PX for sx, sy in spots):
            spots.append((x, y))  # an icon across a cell boundary counts once
    return spots


def grab(path: Path) -> int:
    subprocess.run(["import", "-window", "root", str(path)], check=True, timeout=60)
    return path.stat().st_size


def small_png(png: bytes, max_kb: int) -> bytes:
    """The screenshot as it is if it is small enough, otherwise quantised to fewer colours until it is."""
    if len(png) <= max_kb * 1024:
        return png
    image = Image.open(io.BytesIO(png)).convert("RGB")
    for colors in (256, 128, 64, 32):
        buf = io.BytesIO()
        image.quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG", optimize=True)
        if buf.tell() <= max_kb * 1024:
            return buf.getvalue()
    raise SystemExit(f"the screenshot stays over {max_kb} KB even at 32 colours")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/rerun_frame.png"))
    parser.add_argument("--rerun", default=str(Path(sys.executable).with_name("rerun")))
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=900)
    parser.add_argument("--grab-at-s", type=float, nargs="+", default=[30, 45, 60, 75, 90, 120],
                        help="seconds after Chromium starts at which to grab the screen")
    parser.add_argument("--max-kb", type=int, default=590)
    parser.add_argument("--hover-warnings", action="store_true",
                        help="after the last grab, grab each warning icon's tooltip (hover_<n>.png; needs xdotool)")
    parser.add_argument("--grabs-dir", type=Path, default=Path("/tmp/rerun_grabs"),
                        help="where every grab, the logs and Chromium's profile go (emptied first)")
    args = parser.parse_args(argv)
    if not os.environ.get("DISPLAY"):
        raise SystemExit("no DISPLAY: run this inside xvfb-run (see the docstring)")
    if not args.rrd.is_file():
        raise SystemExit(f"{args.rrd}: no such recording")
    grabs = args.grabs_dir
    shutil.rmtree(grabs, ignore_errors=True)
    grabs.mkdir(parents=True)

    web_port, grpc_port = free_port(), free_port()
    server = start_group([args.rerun, str(args.rrd), "--serve-web", "--bind", "127.0.0.1",
                          "--web-viewer-port", str(web_port), "--port", str(grpc_port)], grabs / "rerun.log")
    browser = None
    try:
        wait_http(f"http://127.0.0.1:{web_port}/", 60)
        url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy&renderer=webgl"
        browser = start_group([CHROMIUM, "--no-sandbox", "--test-type", f"--user-data-dir={grabs / 'profile'}",
                               "--no-first-run", "--window-position=0,0", f"--window-size={args.width},{args.height}",
                               *GL_FLAGS, f"--app={url}"],
                              grabs / "chromium.log")
        started = time.monotonic()
        sizes: dict[Path, int] = {}
        for at in sorted(args.grab_at_s):
            time.sleep(max(0.0, started + at - time.monotonic()))
            path = grabs / f"grab_{int(at):03d}.png"
            sizes[path] = grab(path)
            print(f"{path.name}: {sizes[path] / 1024:.0f} KB", flush=True)
        if args.hover_warnings:
            for n, (x, y) in enumerate(warning_icons(path)):
                subprocess.run(["xdotool", "mousemove", str(x), str(y)], check=True, timeout=10)
                time.sleep(8)  # a software frame or two for the tooltip
                print(f"hover_{n}.png: the pointer at ({x}, {y})", flush=True)
                grab(grabs / f"hover_{n}.png")
    finally:
        if browser is not None:
            stop_group(browser)
        stop_group(server)
    best = max(sizes, key=sizes.__getitem__)
    data = small_png(best.read_bytes(), args.max_kb)
    tmp = args.out.with_name(f".{args.out.name}.partial")
    tmp.write_bytes(data)
    tmp.replace(args.out)
    print(f"wrote {args.out} from {best.name} ({len(data) / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
