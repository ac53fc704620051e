"""A 3D rendering of an occupancy grid: every occupied voxel as a square marker at its centre, coloured
by class, seen from behind and above the ego (matplotlib 3D scatter: far faster than `ax.voxels` for
the ~10^4 occupied voxels of a scene, and the picture reads the same).
Shape legend: X/Y/Z an occupancy grid in (x, y, z) order."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from occvla.constants import OCC_FREE_CLASS, OCC_RANGE_MAX_M, OCC_RANGE_MIN_M  # noqa: E402
from occvla.viz.bev import class_legend_handles  # noqa: E402
from occvla.viz.palette import OCC_CLASS_COLORS  # noqa: E402
from occvla.viz.prediction import save_figure_atomic  # noqa: E402

FIGSIZE_IN = (8.0, 6.0)
DPI = 110
ELEVATION_DEG = 35.0  # camera above the scene ...
AZIMUTH_DEG = 200.0  # ... behind the ego (looking along +x), slightly to its right
MAX_POINTS = 40_000  # a denser grid is subsampled deterministically (every k-th voxel)
MARKER_AREA_PT2 = 4.0


def voxel_centres(occ_XYZ: np.ndarray, range_min_m=OCC_RANGE_MIN_M, range_max_m=OCC_RANGE_MAX_M):
    """(N, 3) centres (m, ego frame) and (N,) class ids of the non-free voxels of a grid of any resolution."""
    occ_XYZ = np.asarray(occ_XYZ)
    if occ_XYZ.ndim != 3:
        raise ValueError(f"occupancy must be (X, Y, Z) class ids, got shape {occ_XYZ.shape}")
    lo, hi = np.asarray(range_min_m, dtype=np.float64), np.asarray(range_max_m, dtype=np.float64)
    voxel_m = (hi - lo) / np.asarray(occ_XYZ.shape)
    idx = np.argwhere(occ_XYZ != OCC_FREE_CLASS)
    classes = occ_XYZ[tuple(idx.T)]
    return idx * voxel_m + voxel_m / 2 + lo, classes


def render_voxels_3d(occ_XYZ: np.ndarray, path: Path, title: str = "predicted occupancy (3D)",
                     mask_XYZ: np.ndarray | None = None) -> Path:
    """Render the non-free voxels (only those inside `mask_XYZ` when given); returns `path`."""
    grid = np.asarray(occ_XYZ)
    if mask_XYZ is not None:
        grid = np.where(np.asarray(mask_XYZ, dtype=bool), grid, OCC_FREE_CLASS)
    centres, classes = voxel_centres(grid)
    if len(classes) > MAX_POINTS:
        keep = slice(None, None, -(-len(classes) // MAX_POINTS))
        centres, classes = centres[keep], classes[keep]
    fig = plt.figure(figsize=FIGSIZE_IN, dpi=DPI)
    ax = fig.add_subplot(projection="3d")
    if len(classes):
        ax.scatter(centres[:, 0], centres[:, 1], centres[:, 2], c=OCC_CLASS_COLORS[classes] / 255.0,
                   marker="s", s=MARKER_AREA_PT2, depthshade=False, linewidths=0)
    ax.scatter([0.0], [0.0], [0.0], c="black", marker="^", s=60, label="ego")
    (x0, y0, z0), (x1, y1, z1) = OCC_RANGE_MIN_M, OCC_RANGE_MAX_M
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_zlim(z0, z1)
    # Metres on every axis: the 6.4 m of height must not be stretched to the 80 m of the ground plane.
    ax.set_box_aspect((x1 - x0, y1 - y0, (z1 - z0) * 2))
    ax.view_init(elev=ELEVATION_DEG, azim=AZIMUTH_DEG)
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{title}: {len(classes)} occupied voxels shown", fontsize=9)
    fig.legend(handles=class_legend_handles(set(classes.tolist())), loc="center right", fontsize=7)
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
