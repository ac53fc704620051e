"""Ray casting through the ego-centred Occ3D voxel grid with precomputed ray paths.

The rig is fixed in the ego frame and the grid is ego-centred, so the ordered list of voxels each
pixel's ray crosses never changes: it is computed once (`RayPaths.build`, an Amanatides-Woo voxel
traversal) and every frame only reads the frame's classes along those lists until the first
occupied voxel. The loops are compiled with numba (plain numpy gathers every step of every ray
before it can find the first hit; the compiled loop stops at the first hit).
Shape legend: R rays, K steps along a ray, N = X*Y*Z voxels (+1 sentinel, always free).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from occvla.constants import OCC_FREE_CLASS, OCC_GRID_SHAPE, OCC_RANGE_MIN_M, OCC_VOXEL_SIZE_M

NUM_VOXELS = int(np.prod(OCC_GRID_SHAPE))
SENTINEL = NUM_VOXELS  # index of an extra always-free cell used as padding
_SHAPE = np.asarray(OCC_GRID_SHAPE, dtype=np.int64)
_RANGE_MIN = np.asarray(OCC_RANGE_MIN_M, dtype=np.float64)


@numba.njit(cache=True)
def _traverse(origin, direction, shape, range_min, voxel, out, write):
    """Amanatides-Woo traversal from `origin` (inside the grid); returns the number of voxels.
    Writes the flat voxel indices into `out` when `write`."""
    idx = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    t_max = np.empty(3, np.float64)
    t_delta = np.empty(3, np.float64)
    for a in range(3):
        p = (origin[a] - range_min[a]) / voxel
        idx[a] = int(np.floor(p))
        if direction[a] > 0:
            step[a] = 1
            t_max[a] = ((idx[a] + 1) * voxel + range_min[a] - origin[a]) / direction[a]
            t_delta[a] = voxel / direction[a]
        elif direction[a] < 0:
            step[a] = -1
            t_max[a] = (idx[a] * voxel + range_min[a] - origin[a]) / direction[a]
            t_delta[a] = -voxel / direction[a]
        else:
            step[a] = 0
            t_max[a] = np.inf
            t_delta[a] = np.inf
    n = 0
    while 0 <= idx[0] < shape[0] and 0 <= idx[1] < shape[1] and 0 <= idx[2] < shape[2]:
        if write:
            out[n] = (idx[0] * shape[1] + idx[1]) * shape[2] + idx[2]
        n += 1
        a = 0
        if t_max[1] < t_max[a]:
            a = 1
        if t_max[2] < t_max[a]:
            a = 2
        idx[a] += step[a]
        t_max[a] += t_delta[a]
    return n


@numba.njit(cache=True)
def _build(origins, dirs, shape, range_min, voxel, sentinel):
    r = dirs.shape[0]
    lengths = np.empty(r, np.int32)
    dummy = np.empty(1, np.int32)
    for i in range(r):
        lengths[i] = _traverse(origins[i], dirs[i], shape, range_min, voxel, dummy, False)
    k = max(1, lengths.max())
    paths = np.full((r, k), sentinel, np.int32)
    for i in range(r):
        _traverse(origins[i], dirs[i], shape, range_min, voxel, paths[i], True)
    return paths, lengths


@numba.njit(cache=True)
def _first_hit(paths, lengths, occ_flat, free, origins, dirs, shape, range_min, voxel):
    """Per ray: hit voxel (-1 none), its step along the path (-1 none), entry distance into it (inf
    none), entry-face axis (-1 none)."""
    r = paths.shape[0]
    hit = np.full(r, -1, np.int64)
    step = np.full(r, -1, np.int64)
    depth = np.full(r, np.inf)
    face = np.full(r, -1, np.int64)
    for i in range(r):
        for k in range(lengths[i]):
            v = paths[i, k]
            if occ_flat[v] != free:
                hit[i] = v
                step[i] = k
                iz = v % shape[2]
                iy = (v // shape[2]) % shape[1]
                ix = v // (shape[1] * shape[2])
                ijk = (ix, iy, iz)
                best = -np.inf
                best_a = 2
                for a in range(3):
                    d = dirs[i, a]
                    if d != 0.0:
                        lo = range_min[a] + ijk[a] * voxel
                        t1 = (lo - origins[i, a]) / d
                        t2 = (lo + voxel - origins[i, a]) / d
                        tn = min(t1, t2)
                        if tn > best:
                            best = tn
                            best_a = a
                depth[i] = max(best, 0.0)
                face[i] = best_a
                break
    return hit, step, depth, face


@numba.njit(cache=True)
def _mark_traversed(paths, hit_step, carve, mask):
    """mask[v] = True for every voxel a carving ray crosses before its first hit."""
    for i in range(paths.shape[0]):
        if carve[i]:
            for k in range(hit_step[i]):
                mask[paths[i, k]] = True


@dataclass
class Hits:
    voxel_R: np.ndarray  # int64, -1 = no hit inside the grid
    step_R: np.ndarray  # int64 index of the hit voxel in the ray's path, -1 = none
    depth_R: np.ndarray  # float64 distance to the entry of the hit voxel (inf = none)
    face_R: np.ndarray  # int64 entry-face axis (0 x, 1 y, 2 z), -1 = none


@dataclass
class RayPaths:
    origins_R3: np.ndarray  # float64
    dirs_R3: np.ndarray  # float64, unit
    paths_RK: np.ndarray  # int32 voxel indices in order, SENTINEL-padded
    lengths_R: np.ndarray  # int32 number of valid steps

    @classmethod
    def build(cls, origins_R3: np.ndarray, dirs_R3: np.ndarray) -> RayPaths:
        dirs = np.ascontiguousarray(dirs_R3, dtype=np.float64)
        origins = np.ascontiguousarray(np.broadcast_to(np.asarray(origins_R3, dtype=np.float64), dirs.shape))
        paths, lengths = _build(origins, dirs, _SHAPE, _RANGE_MIN, OCC_VOXEL_SIZE_M, SENTINEL)
        return cls(origins, dirs, paths, lengths)

    def cast(self, occ_flat: np.ndarray) -> Hits:
        """First occupied voxel along every ray (occ_flat: N + 1 classes, see flat_with_sentinel)."""
        hit, step, depth, face = _first_hit(self.paths_RK, self.lengths_R, occ_flat, OCC_FREE_CLASS,
                                            self.origins_R3, self.dirs_R3, _SHAPE, _RANGE_MIN, OCC_VOXEL_SIZE_M)
        return Hits(hit, step, depth, face)

    def mark_traversed(self, hits: Hits, carve_R: np.ndarray, mask_flat: np.ndarray) -> None:
        """Set mask_flat (N + 1 bools) on the free voxels that the rays with carve_R cross before their
        hit (rays without a hit carve nothing: no return)."""
        _mark_traversed(self.paths_RK, hits.step_R, carve_R & (hits.step_R >= 0), mask_flat)


def flat_with_sentinel(semantics_XYZ: np.ndarray) -> np.ndarray:
    return np.concatenate([semantics_XYZ.ravel(), np.array([OCC_FREE_CLASS], dtype=semantics_XYZ.dtype)])
