"""Bird's-eye view of an occupancy grid with the ego trajectory (ego frame: x forward drawn up,
y left drawn left). Shape legend: X/Y/Z an occupancy grid in (x, y, z) order, T horizon."""

from __future__ import annotations

import numpy as np
from matplotlib import patheffects
from matplotlib.axes import Axes
from matplotlib.patches import Rectangle

from occvla.constants import (
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    OCC_CLASS_NAMES,
    OCC_FREE_CLASS,
    OCC_RANGE_MAX_M,
    OCC_RANGE_MIN_M,
)
from occvla.core.meta_action import MetaAction
from occvla.viz.palette import OCC_CLASS_COLORS

UNOBSERVED_DIM = 0.45  # brightness factor of columns outside the mask
# Outlined lines stay visible on every class colour.
_OUTLINE = [patheffects.Stroke(linewidth=4, foreground="black"), patheffects.Normal()]
HISTORY_STYLE = dict(color="white", marker="o", markersize=3, linewidth=2.0, label="history", path_effects=_OUTLINE)
FUTURE_STYLE = dict(color="cyan", marker="o", markersize=4, linewidth=2.5, label="future (GT)", path_effects=_OUTLINE)
PREDICTED_STYLE = dict(color="orange", marker="x", markersize=5, linewidth=2.0, label="predicted", path_effects=_OUTLINE)


def bev_classes(occ_XYZ: np.ndarray) -> np.ndarray:
    """(X, Y): the class of the highest non-free voxel of each column, free where the column is empty."""
    occupied = occ_XYZ != OCC_FREE_CLASS
    top_z = occ_XYZ.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    top = np.take_along_axis(occ_XYZ, top_z[:, :, None], axis=2)[:, :, 0]
    return np.where(occupied.any(axis=2), top, OCC_FREE_CLASS)


def bev_rgb(occ_XYZ: np.ndarray, mask_XYZ: np.ndarray | None = None) -> np.ndarray:
    """(X, Y, 3) uint8 colours; columns with no voxel inside `mask_XYZ` are dimmed."""
    rgb = OCC_CLASS_COLORS[bev_classes(occ_XYZ)].astype(np.float32)
    if mask_XYZ is not None:
        rgb[~mask_XYZ.any(axis=2)] *= UNOBSERVED_DIM
    return rgb.astype(np.uint8)


def draw_bev(
    ax: Axes,
    occ_XYZ: np.ndarray,
    mask_XYZ: np.ndarray | None = None,
    history_T2: np.ndarray | None = None,
    future_T2: np.ndarray | None = None,
    future_valid_T: np.ndarray | None = None,
    predicted_T2: np.ndarray | None = None,
    meta_action: MetaAction | None = None,
    predicted_meta_action: MetaAction | None = None,
    title: str | None = None,
    range_min_m: tuple[float, float] = OCC_RANGE_MIN_M[:2],
    range_max_m: tuple[float, float] = OCC_RANGE_MAX_M[:2],
    legend: bool = True,
) -> None:
    """Draw the BEV on `ax`. Any occupancy grid resolution works (label or model grid); it spans
    `range_min_m`..`range_max_m`."""
    (x0, y0), (x1, y1) = range_min_m, range_max_m
    ax.imshow(bev_rgb(occ_XYZ, mask_XYZ), origin="lower", extent=(y0, y1, x0, x1), interpolation="nearest")
    ax.set_xlim(y1, y0)  # +y (left of the ego) on the left of the picture
    ax.set_ylim(x0, x1)
    ax.add_patch(Rectangle((-EGO_WIDTH_M / 2, -EGO_LENGTH_M / 2), EGO_WIDTH_M, EGO_LENGTH_M,
                           facecolor="black", edgecolor="yellow", linewidth=1.0, zorder=3))
    origin = np.zeros((1, 2))
    if history_T2 is not None:
        path = np.concatenate([np.asarray(history_T2), origin])
        ax.plot(path[:, 1], path[:, 0], zorder=4, **HISTORY_STYLE)
    if future_T2 is not None:
        future = np.asarray(future_T2)
        if future_valid_T is not None:
            future = future[np.asarray(future_valid_T, dtype=bool)]
        path = np.concatenate([origin, future])
        ax.plot(path[:, 1], path[:, 0], zorder=5, **FUTURE_STYLE)
    if predicted_T2 is not None:
        path = np.concatenate([origin, np.asarray(predicted_T2)])
        ax.plot(path[:, 1], path[:, 0], zorder=6, **PREDICTED_STYLE)
    lines = []
    if meta_action is not None:
        lines.append(f"GT: {meta_action.velocity.text}, {meta_action.direction.text}")
    if predicted_meta_action is not None:
        lines.append(f"pred: {predicted_meta_action.velocity.text}, {predicted_meta_action.direction.text}")
    if lines:
        ax.text(0.02, 0.98, "\n".join(lines), transform=ax.transAxes, va="top", ha="left", fontsize=8,
                color="black", bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"))
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward +)")
    if title:
        ax.set_title(title, fontsize=9)
    if legend and any(v is not None for v in (history_T2, future_T2, predicted_T2)):
        ax.legend(loc="lower right", fontsize=7)


def box_corners_N42(centers_N2: np.ndarray, yaws_N: np.ndarray, lengths_widths_N2: np.ndarray) -> np.ndarray:
    """Corners (front-left, front-right, back-right, back-left) of oriented boxes in the x-y plane."""
    half = np.asarray(lengths_widths_N2, dtype=np.float64)[:, None, :] / 2
    unit = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)[None]
    local = unit * half  # (N, 4, 2) in each box's frame
    c, s = np.cos(yaws_N)[:, None], np.sin(yaws_N)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1) + np.asarray(centers_N2, dtype=np.float64)[:, None, :]


def draw_boxes(ax: Axes, centers_N2, yaws_N, lengths_widths_N2, color: str = "yellow", label: str | None = None) -> None:
    """Outline oriented boxes (e.g. annotated agents, ego frame) on a BEV drawn by `draw_bev`."""
    if len(centers_N2) == 0:
        return
    corners = box_corners_N42(np.asarray(centers_N2), np.asarray(yaws_N), np.asarray(lengths_widths_N2))
    for i, box in enumerate(corners):
        closed = np.concatenate([box, box[:1]])
        ax.plot(closed[:, 1], closed[:, 0], color=color, linewidth=0.8, zorder=3, label=label if i == 0 else None)


def class_legend_handles(class_ids) -> list:
    """Legend patches for the classes present in a picture."""
    return [
        Rectangle((0, 0), 1, 1, facecolor=OCC_CLASS_COLORS[c] / 255.0, label=OCC_CLASS_NAMES[c])
        for c in sorted(set(int(c) for c in class_ids))
    ]
