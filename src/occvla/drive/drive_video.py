"""A route's GIF (Pillow): per 0.5 s step a bird's-eye view around the ego (forward up: the road, the
agents, the ego's trace so far and its plan), the front camera, and the step's meta action and chain of
thought / the expert's reason as text, so a person can see why a route's score is low."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from occvla.atomic_write import write_file_atomic
from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M
from occvla.drive.closed_loop import RouteResult, VideoFrame
from occvla.sim.drivable_area import drivable_area
from occvla.sim.world import Layout

PANEL_PX = 240
BEV_HALF_RANGE_M = 30.0  # the BEV shows 60 x 60 m around the ego
TEXT_PX = 64
FRAME_MS = 250  # played at twice real time
COLOURS = {"road": (70, 70, 78), "ground": (30, 34, 30), "ego": (40, 200, 255), "trace": (255, 255, 255),
           "plan": (255, 80, 200), "vehicle": (255, 170, 60), "human": (255, 60, 60), "other": (190, 190, 190)}


def _to_px(pose, x, y):
    """Global (x, y) -> BEV pixels: ego at the centre, its heading up."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = np.asarray(x) - pose[0], np.asarray(y) - pose[1]
    fwd, left = c * dx + s * dy, -s * dx + c * dy
    scale = PANEL_PX / (2 * BEV_HALF_RANGE_M)
    return PANEL_PX / 2 - left * scale, PANEL_PX / 2 - fwd * scale


def _poly(pose, cx, cy, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(cx + c * dx - s * dy, cy + s * dx + c * dy)
           for dx, dy in ((length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2), (-length / 2, width / 2))]
    return [tuple(map(float, _to_px(pose, x, y))) for x, y in pts]


def _bev(frame: VideoFrame, road_xy: np.ndarray, trace: list[tuple[float, float]]) -> Image.Image:
    """`road_xy`: the drivable area's outline (global), the one the scorers read."""
    img = Image.new("RGB", (PANEL_PX, PANEL_PX), COLOURS["ground"])
    draw = ImageDraw.Draw(img)
    pose = frame.pose
    px, py = _to_px(pose, road_xy[:, 0], road_xy[:, 1])
    draw.polygon([(float(x), float(y)) for x, y in zip(px, py, strict=True)], fill=COLOURS["road"])
    for x, y, yaw, length, width, category in frame.agents:
        if math.hypot(x - pose[0], y - pose[1]) > 1.5 * BEV_HALF_RANGE_M:
            continue
        kind = "human" if category.startswith("human") else "vehicle" if category.startswith("vehicle") else "other"
        draw.polygon(_poly(pose, x, y, yaw, length, width), fill=COLOURS[kind])
    if len(trace) > 1:
        draw.line([tuple(map(float, _to_px(pose, x, y))) for x, y in trace], fill=COLOURS["trace"], width=1)
    plan = [tuple(map(float, _to_px(pose, x, y))) for x, y in frame.plan_xy]
    draw.line([tuple(map(float, _to_px(pose, pose[0], pose[1]))), *plan], fill=COLOURS["plan"], width=2)
    draw.polygon(_poly(pose, pose[0], pose[1], pose[2], EGO_LENGTH_M, EGO_WIDTH_M), fill=COLOURS["ego"])
    return img


def route_frames(result: RouteResult, layout: Layout) -> list[Image.Image]:
    road_xy = np.asarray(drivable_area(layout).exterior.coords)
    frames = []
    for k, frame in enumerate(result.video):
        canvas = Image.new("RGB", (2 * PANEL_PX, PANEL_PX + TEXT_PX), (0, 0, 0))
        canvas.paste(_bev(frame, road_xy, result.trace_xy[: k + 1]), (0, 0))
        if frame.front_camera is not None:
            canvas.paste(Image.fromarray(frame.front_camera).resize((PANEL_PX, PANEL_PX)), (PANEL_PX, 0))
        draw = ImageDraw.Draw(canvas)
        head = f"{result.route.route_id} {result.route.scenario}  t={frame.t_s:.1f}s  {result.policy}"
        body = " | ".join(t for t in (frame.meta_action, frame.text) if t)
        lines = [head, *textwrap.wrap(body, 78)[:3]]
        draw.multiline_text((4, PANEL_PX + 2), "\n".join(lines), fill=(255, 255, 255), spacing=2)
        frames.append(canvas)
    return frames


def write_route_gif(path: Path, result: RouteResult, layout: Layout) -> Path | None:
    """The route's GIF (atomically), or None when the run recorded no frames."""
    frames = route_frames(result, layout)
    if not frames:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)

    def save(tmp: Path) -> None:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=FRAME_MS, loop=0)

    return write_file_atomic(path, save)
