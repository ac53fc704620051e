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


# Bytes-per-word views used to test a run of z-neighbours for "all free" in one comparison.
_WORD_DTYPES = {2: np.uint16, 4: np.uint32, 8: np.uint64}
# Added to every present object class's count so any object outranks any stuff class in one argmax.
_OBJECT_BONUS = 1 << 20


def _free_blocks(semantics_XYZ: np.ndarray, grid_xyz: tuple[int, int, int]) -> np.ndarray:
    """bool (x, y, z): True where every voxel of the block is free."""
    fx, fy, fz = block_factors(semantics_XYZ.shape, grid_xyz)
    if fz in _WORD_DTYPES and semantics_XYZ.flags.c_contiguous:
        # fz consecutive uint8 along z are one machine word: all free <=> the word is 0x1111...
        word = _WORD_DTYPES[fz]
        free = semantics_XYZ.view(word) == word(int.from_bytes(bytes([OCC_FREE_CLASS]) * fz, "little"))
    else:
        free = _reduce_blocks(semantics_XYZ, (semantics_XYZ.shape[0], semantics_XYZ.shape[1], grid_xyz[2]),
                              np.minimum) == OCC_FREE_CLASS
    return _reduce_blocks(free, (grid_xyz[0], grid_xyz[1], grid_xyz[2]), np.logical_and) if (fx, fy) != (1, 1) else free


def pool_semantics(semantics_XYZ: np.ndarray, grid_xyz: tuple[int, int, int]) -> np.ndarray:
    """Pool class ids to `grid_xyz` by the rule in the module docstring; returns uint8 (x, y, z)."""
    grid_xyz = tuple(grid_xyz)
    if tuple(semantics_XYZ.shape) == grid_xyz:
        return semantics_XYZ.astype(np.uint8, copy=False)
    fx, fy, fz = block_factors(semantics_XYZ.shape, grid_xyz)
    semantics_XYZ = np.ascontiguousarray(semantics_XYZ, dtype=np.uint8)
    pooled = np.full(grid_xyz, OCC_FREE_CLASS, dtype=np.uint8)
    # Most blocks are all free; only the others need a look.
    blocks_K = np.flatnonzero(~_free_blocks(semantics_XYZ, grid_xyz))
    if blocks_K.size == 0:
        return pooled
    _, full_y, full_z = semantics_XYZ.shape
    bx, by, bz = np.unravel_index(blocks_K, grid_xyz)
    first_K = (bx * fx) * (full_y * full_z) + (by * fy) * full_z + bz * fz
    flat = semantics_XYZ.reshape(-1)
    # One array per position inside the block: elementwise ops over these are far cheaper than
    # reductions along a short inner axis.
    voxels = [np.take(flat, first_K + (i * full_y * full_z + j * full_z + k))
              for i in range(fx) for j in range(fy) for k in range(fz)]
    # Free is the largest id: the minimum is the smallest non-free class, the maximum with free
    # read as 0 the largest; when they agree the block holds a single non-free class, the answer.
    lowest_K = np.minimum.reduce(voxels)
    highest_K = np.maximum.reduce([np.where(v == OCC_FREE_CLASS, 0, v) for v in voxels])
    mixed_M = np.flatnonzero(highest_K != lowest_K)
    if mixed_M.size:
        n = mixed_M.size
        voxels_MF = np.stack([v[mixed_M] for v in voxels], axis=1).astype(np.int64)
        # One bincount over (block * classes + class) counts every class in every mixed block.
        flat_ids = (np.arange(n, dtype=np.int64)[:, None] * NUM_OCC_CLASSES + voxels_MF).ravel()
        counts_MC = np.bincount(flat_ids, minlength=n * NUM_OCC_CLASSES).reshape(n, NUM_OCC_CLASSES)
        score_MC = counts_MC[:, :OCC_FREE_CLASS]
        score_MC[:, :FIRST_STUFF_CLASS] += (score_MC[:, :FIRST_STUFF_CLASS] > 0) * _OBJECT_BONUS
        # argmax: any object beats any stuff, more voxels win, ties go to the lowest id.
        lowest_K[mixed_M] = score_MC.argmax(axis=1)
    pooled.reshape(-1)[blocks_K] = lowest_K
    return pooled


def pool_mask(mask_XYZ: np.ndarray, grid_xyz: tuple[int, int, int]) -> np.ndarray:
    """A model voxel is inside the mask when any label voxel of its block is; returns bool (x, y, z)."""
    if tuple(mask_XYZ.shape) == tuple(grid_xyz):
        return mask_XYZ.astype(bool, copy=False)
    return _reduce_blocks(mask_XYZ.astype(bool, copy=False), grid_xyz, np.logical_or)
