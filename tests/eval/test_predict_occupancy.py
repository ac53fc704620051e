"""The occupancy outputs of `occvla predict`: the Occ3D-format file and the voxel geometry of its 3D
rendering, against hand-computed values (voxel centre = index * size + size / 2 + range_min)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from occvla.constants import OCC_FREE_CLASS, OCC_GRID_SHAPE
from occvla.data.occ3d import load_occ3d_label
from occvla.eval.predict import write_occ3d_npz
from occvla.viz.voxels3d import render_voxels_3d, voxel_centres

CAR = 4


def test_voxel_centres_at_label_and_coarse_resolution():
    grid = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, dtype=np.uint8)
    grid[0, 0, 0] = CAR
    grid[199, 199, 15] = CAR
    grid[100, 50, 2] = 11
    centres, classes = voxel_centres(grid)
    np.testing.assert_allclose(centres, [[-39.8, -39.8, -0.8], [0.2, -19.8, 0.0], [39.8, 39.8, 5.2]], atol=1e-9)
    assert classes.tolist() == [CAR, 11, CAR]
    coarse = np.full((100, 100, 8), OCC_FREE_CLASS, dtype=np.uint8)
    coarse[0, 99, 7] = CAR  # 0.8 m voxels
    centres, _ = voxel_centres(coarse)
    np.testing.assert_allclose(centres, [[-39.6, 39.6, 5.0]], atol=1e-9)
    with pytest.raises(ValueError, match="must be \\(X, Y, Z\\) class ids"):
        voxel_centres(np.zeros((4, 4)))


def test_occ3d_file_reads_back_through_the_data_layer_and_refuses_other_shapes(tmp_path):
    rng = np.random.default_rng(0)
    semantics = rng.integers(0, 18, size=OCC_GRID_SHAPE).astype(np.uint8)
    path = write_occ3d_npz(tmp_path / "out" / "labels.npz", semantics)
    label = load_occ3d_label(path)
    np.testing.assert_array_equal(label.semantics_XYZ, semantics)
    assert label.mask_camera_XYZ.all() and label.mask_lidar_XYZ.all()
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["labels.npz"]  # no temp file left behind
    with pytest.raises(ValueError, match="Occ3D shape"):
        write_occ3d_npz(tmp_path / "bad.npz", semantics[:100])


def _car_pixels(path) -> int:
    pixels = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3).astype(int)
    return int((np.abs(pixels - np.array([0, 150, 245])).sum(axis=1) < 30).sum())  # palette colour of "car"


def test_3d_rendering_draws_only_voxels_inside_the_mask(tmp_path):
    grid = np.full((100, 100, 8), OCC_FREE_CLASS, dtype=np.uint8)
    grid[30:70, 40:60, 0:3] = CAR
    half = np.zeros(grid.shape, dtype=bool)
    half[50:, :, :] = True
    full = _car_pixels(render_voxels_3d(grid, tmp_path / "full.png"))
    halved = _car_pixels(render_voxels_3d(grid, tmp_path / "half.png", mask_XYZ=half))
    empty = _car_pixels(render_voxels_3d(grid, tmp_path / "empty.png", mask_XYZ=np.zeros(grid.shape, dtype=bool)))
    assert Image.open(tmp_path / "full.png").format == "PNG"
    assert full > halved > empty == 0  # no voxel drawn, and no legend entry for an absent class
