"""Pooling an Occ3D label to a coarser model grid without losing small objects.

Shape legend: X/Y/Z the label grid (200, 200, 16), x/y/z the model grid; each model voxel is a block
of (X/x, Y/y, Z/z) label voxels.

Rule (one pooled voxel per block):
  1. if the block holds any voxel of an object class (ids 0-10: others ... truck), the object class
     with the most voxels in the block;
  2. else if it holds any stuff voxel (ids 11-16: driveable_surface ... vegetation), the stuff class
     with the most voxels;
  3. else free (17).
Ties go to the lower class id. A majority vote would erase a pedestrian (one or two voxels wide)
inside a block of road or free space; preferring any non-free class, and objects over stuff, keeps
it. The pooled mask is True where any voxel of the block is inside the mask.
"""

from __future__ import annotations

import numpy as np

from occvla.constants import NUM_OCC_CLASSES, OCC_CLASS_NAMES, OCC_FREE_CLASS

# Object ("thing") classes come before the stuff classes in the Occ3D id order.
FIRST_STUFF_CLASS = OCC_CLASS_NAMES.index("driveable_surface")  # 11


def block_factors(label_shape_XYZ: tuple[int, int, int], grid_xyz: tuple[int, int, int]) -> tuple[int, int, int]:
    factors = []
    for axis, (full, coarse) in enumerate(zip(label_shape_XYZ, grid_xyz, strict=True)):
        if coarse <= 0 or full % coarse != 0:
            raise ValueError(f"model grid axis {axis} size {coarse} must divide the label size {full}")
        factors.append(full // coarse)
    return tuple(factors)


def _reduce_blocks(array_XYZ: np.ndarray, grid_xyz: tuple[int, int, int], ufunc: np.ufunc) -> np.ndarray:
    """Reduce each block with an elementwise ufunc over strided slices (much faster than a
    reduction over the axes of a 6-D reshape)."""
    factors = block_factors(array_XYZ.shape, grid_xyz)
    out = array_XYZ
    for axis, factor in enumerate(factors):
        if factor > 1:
            slices = [out[(slice(None),) * axis + (slice(k, None, factor),)] for k in range(factor)]
            out = ufunc.reduce(slices)
    return out


def pool_semantics(semantics_XYZ: np.ndarray, grid_xyz: tuple[int, int, int]) -> np.ndarray:
    """Pool class ids to `grid_xyz` by the rule in the module docstring; returns uint8 (x, y, z)."""
    if tuple(semantics_XYZ.shape) == tuple(grid_xyz):
        return semantics_XYZ.astype(np.uint8, copy=False)
    fx, fy, fz = block_factors(semantics_XYZ.shape, grid_xyz)
    pooled = np.full(grid_xyz, OCC_FREE_CLASS, dtype=np.uint8)
    # Free is the largest id, so a block holds something exactly when its minimum is below free;
    # only those (a few percent of blocks) need class counts.
    bx, by, bz = np.nonzero(_reduce_blocks(semantics_XYZ, grid_xyz, np.minimum) < OCC_FREE_CLASS)
    if bx.size == 0:
        return pooled
    ox, oy, oz = (a.ravel() for a in np.meshgrid(np.arange(fx), np.arange(fy), np.arange(fz), indexing="ij"))
    voxels_KF = semantics_XYZ[
        (bx * fx)[:, None] + ox[None], (by * fy)[:, None] + oy[None], (bz * fz)[:, None] + oz[None]
    ]
    n_blocks = bx.size
    # One bincount over (block * classes + class) counts every class in every occupied block.
    flat = (np.arange(n_blocks)[:, None] * NUM_OCC_CLASSES + voxels_KF).ravel()
    counts = np.bincount(flat, minlength=n_blocks * NUM_OCC_CLASSES).reshape(n_blocks, NUM_OCC_CLASSES)
    objects = counts[:, :FIRST_STUFF_CLASS]
    stuff = counts[:, FIRST_STUFF_CLASS:OCC_FREE_CLASS]
    # argmax ties go to the lowest id; blocks with neither stay free.
    chosen = np.where(
        objects.max(axis=1) > 0,
        objects.argmax(axis=1),
        np.where(stuff.max(axis=1) > 0, FIRST_STUFF_CLASS + stuff.argmax(axis=1), OCC_FREE_CLASS),
    )
    pooled[bx, by, bz] = chosen
    return pooled


def pool_mask(mask_XYZ: np.ndarray, grid_xyz: tuple[int, int, int]) -> np.ndarray:
    """A model voxel is inside the mask when any label voxel of its block is; returns bool (x, y, z)."""
    if tuple(mask_XYZ.shape) == tuple(grid_xyz):
        return mask_XYZ.astype(bool, copy=False)
    return _reduce_blocks(mask_XYZ.astype(bool, copy=False), grid_xyz, np.logical_or)
