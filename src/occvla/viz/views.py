"""Tiling the 6 camera views the way nuScenes pictures them: front row FRONT_LEFT, FRONT,
FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT (each as its camera sees it).
Shape legend: V views, H/W image size."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from occvla.constants import CAMERA_NAMES

TILE_LAYOUT: tuple[tuple[str, ...], ...] = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
LABEL_COLOR = (255, 255, 0)
LABEL_OFFSET_PX = 3


def tile_views(images: list[np.ndarray], names: tuple[str, ...] = CAMERA_NAMES, label: bool = True) -> np.ndarray:
    """`images[i]` (H, W, 3) uint8 is camera `names[i]`; returns (2H, 3W, 3) uint8. Views of other
    sizes are resized to the first view's size."""
    if len(images) != len(names) or set(names) != set(CAMERA_NAMES):
        raise ValueError(f"need one image per camera {CAMERA_NAMES}, got {len(images)} for {names}")
    by_name = dict(zip(names, images, strict=True))
    h, w = np.asarray(images[0]).shape[:2]
    canvas = Image.new("RGB", (3 * w, 2 * h))
    draw = ImageDraw.Draw(canvas)
    for row, cams in enumerate(TILE_LAYOUT):
        for col, cam in enumerate(cams):
            view = Image.fromarray(np.asarray(by_name[cam], dtype=np.uint8))
            if view.size != (w, h):
                view = view.resize((w, h), Image.BILINEAR)
            canvas.paste(view, (col * w, row * h))
            if label:
                draw.text((col * w + LABEL_OFFSET_PX, row * h + LABEL_OFFSET_PX), cam.removeprefix("CAM_"), fill=LABEL_COLOR)
    return np.asarray(canvas)
