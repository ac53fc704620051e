"""Per-object visibility in the six cameras, as nuScenes' visibility token defines it: the fraction
of an annotation visible in the images, where only *other* things occlude (nuScenes bins it 0-40 %,
40-60 %, 60-80 %, 80-100 %). A vehicle seen end-on shows one face, but its hidden inside is hidden by
itself, not occluded: it is fully visible.

Computed over an object's voxels that project into some camera of the mask rig (sensors.py's
fixed-resolution depth buffer, so the value does not depend on the image size): a voxel counts as
seen if, at one of the four pixel centres around its projection, its centre lies in front of the
pixel's first surface (the depth test of sensors._mark_visible, whose 2 x 2 block max is "any of the
four") or that first surface belongs to the same object. visibility = seen / in view; 0 for an object
no camera's view holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numba
import numpy as np


class CameraProjection(Protocol):
    """Where the voxel centres fall in one camera (sensors._project_camera; sensors.py imports this
    module, so the type is stated here)."""

    voxel: np.ndarray  # int32 voxel ids inside the view
    pixel: np.ndarray  # int32 id of the 2 x 2 pixel block around each projection, j0 * (width - 1) + i0
    dist: np.ndarray  # float32 distance of each voxel centre from the camera


@numba.njit(cache=True)
def _mark_unoccluded(in_view, seen, owner, voxel, pixel, dist, hit_voxel, depth, width, tol):
    """For one camera: in_view[v] for every object voxel it projects; seen[v] where one of the 2 x 2
    pixels around v's projection (pixel: the block id j0 * (width - 1) + i0 of sensors._project_camera)
    shows v's centre in front of its first surface, or shows v's own object first."""
    for i in range(voxel.shape[0]):
        v = voxel[i]
        obj = owner[v]
        if obj == 0:
            continue
        in_view[v] = True
        if seen[v]:
            continue
        j0 = pixel[i] // (width - 1)
        i0 = pixel[i] % (width - 1)
        for dj in range(2):
            for di in range(2):
                p = (j0 + dj) * width + i0 + di
                h = hit_voxel[p]
                if dist[i] < depth[p] + tol or (h >= 0 and owner[h] == obj):
                    seen[v] = True


def object_visibility(instance_flat: np.ndarray, projections: Sequence[CameraProjection], hit_voxel_R: np.ndarray, depth_R: np.ndarray,
                      image_size: int, tol: float) -> np.ndarray:
    """float64 (max instance id + 1,): the visible fraction of each object, indexed by instance id
    (0, the static world, is always 0).

    instance_flat: int32 (N,) object id of every voxel (occupancy.voxelise's instance grid, flat);
    projections: per camera, the voxel / block-pixel / distance lists of sensors._project_camera;
    hit_voxel_R, depth_R: the first hit of every mask-rig ray, cameras in rig order, image_size^2 each."""
    n = instance_flat.shape[0]
    in_view = np.zeros(n, dtype=np.bool_)
    seen = np.zeros(n, dtype=np.bool_)
    pixels = image_size * image_size
    for c, proj in enumerate(projections):
        rays = slice(c * pixels, (c + 1) * pixels)
        _mark_unoccluded(in_view, seen, instance_flat, proj.voxel, proj.pixel, proj.dist, hit_voxel_R[rays],
                         depth_R[rays], image_size, tol)
    size = int(instance_flat.max(initial=0)) + 1
    in_view_count = np.bincount(instance_flat[in_view], minlength=size)
    seen_count = np.bincount(instance_flat[seen], minlength=size)
    out = np.zeros(size, dtype=np.float64)
    np.divide(seen_count, in_view_count, out=out, where=in_view_count > 0)
    out[0] = 0.0
    return out
