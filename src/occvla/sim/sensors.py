"""Camera images, lidar points and the Occ3D visibility masks of one voxelised frame.

Everything that depends only on the rig (ray paths, where every voxel centre projects in every
camera and in the lidar's beam/azimuth image) is precomputed once per image size. Images larger
than RENDER_MAX_SIDE (nuScenes' 1600 x 900) are rendered at an integer fraction of their size and
upscaled. Per frame: cast the rays (first occupied voxel) and shade; then the masks, as Occ3D
builds them from its accumulated lidar and the cameras:

- mask_lidar (observed by the lidar): the voxel of every return of the key-frame sweep; the free
  voxels a ray crosses before its return (only rays aimed at or below the horizon that return from
  something standing on the ground carve free space: the real sample's masks hold no free voxel in
  the two layers above the road and few above the sensor); every occupied voxel the sweep sees
  between its beams (Occ3D's accumulated sweeps and densification observe whole surfaces, not 32
  rings); and every voxel of an annotated object with a return (its points, gathered over the scene
  in its box frame, fill it: the real sample's object voxels are all lidar-observed).
- mask_camera: the lidar-observed voxels a camera sees. A voxel is camera-visible if its centre
  lies in front of the first surface on its pixel's line of sight, or is that surface (a depth test
  of voxel centres against the per-pixel hit depth: dense at any image size, as the full-resolution
  rays of Occ3D's camera visibility are); an object a camera sees is seen whole, its solid inside
  included (the real sample's camera mask holds nearly all of its vehicle voxels).
tests/sim/test_occ3d_likeness.py measures each of these properties on the real sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from PIL import Image

from occvla.constants import (
    NUM_OCC_CLASSES,
    OCC_FREE_CLASS,
    OCC_GRID_SHAPE,
    OCC_RANGE_MIN_M,
    OCC_VOXEL_SIZE_M,
)
from occvla.sim.drawn_boxes import FACE_DEPTH_TOLERANCE_M, FrameDrawing, first_hits
from occvla.sim.occupancy import XC, YC, ZC, ego_to_global_xy
from occvla.sim.raycast import NUM_VOXELS, Hits, RayPaths, flat_with_sentinel
from occvla.sim.rig import (
    LIDAR_AZIMUTH_BINS,
    LIDAR_BEAMS,
    LIDAR_ELEVATION_DEG,
    LIDAR_YAW_RAD,
    MIN_IMAGE_SIZE,
    Camera,
    camera_rays,
    lidar_rays,
    make_rig,
    yaw_matrix,
)
from occvla.sim.visibility import object_visibility
from occvla.sim.world import (
    DRIVEABLE,
    GROUND_TOP_Z,
    MANMADE,
    MARK_WHITE,
    MARK_YELLOW,
    OTHER_FLAT,
    SIDEWALK,
    TERRAIN,
    Layout,
)

# Class colours (RGB) for rendering; index = Occ3D class id.
PALETTE = np.array(
    [
        (120, 120, 120), (255, 120, 50), (255, 150, 200), (235, 215, 30), (40, 110, 220), (0, 200, 200),
        (200, 60, 160), (230, 30, 30), (255, 160, 0), (135, 60, 0), (150, 60, 210), (72, 72, 78),
        (139, 130, 120), (165, 160, 170), (105, 145, 60), (196, 176, 150), (30, 115, 35), (0, 0, 0),
    ],
    dtype=np.float32,
)
assert len(PALETTE) == NUM_OCC_CLASSES
MARK_COLOURS = {MARK_WHITE: (235, 235, 235), MARK_YELLOW: (230, 195, 40)}
SKY_TOP, SKY_HORIZON = np.array((90, 140, 215), np.float32), np.array((200, 220, 240), np.float32)
HAZE = np.array((190, 200, 210), np.float32)
HAZE_DISTANCE_M = 90.0
FACE_SHADE = np.array([0.82, 0.68, 1.0], np.float32)  # entry face along x / y / z (tops are lit)
SURFACE_TOLERANCE_M = 0.5 * OCC_VOXEL_SIZE_M * math.sqrt(3)  # centre of a surface voxel behind its entry point
# The camera mask's depth buffer has a fixed resolution, whatever the image size: at 112 px a pixel
# of the front camera spans about one voxel at the grid's 40 m edge, so every voxel centre falls in a
# pixel that sees it, and the labels are identical for every image size.
MASK_IMAGE_SIZE = 112
# Rays are cast at most this many pixels a side. A larger image is rendered at an integer fraction
# of its size and upscaled (bilinear): the world is flat-shaded boxes, so little is lost, and 1600 x
# 900 cast in full would be 16x the rays of the 400 x 225 it is rendered at. The intrinsics of every
# size share one field of view (rig.py), so the upscaled image is the full-size camera's.
RENDER_MAX_SIDE = 448
LIDAR_POINT_STRIDE = (4, 8)  # the written point cloud keeps every 4th beam and 8th firing (file size)
# Which lidar rays carve free space (module docstring): those aimed at or below the horizon (the
# HDL-32E's level beam is at 0 deg, the next one up at +1.33) whose return is not flat ground.
CARVE_MAX_ELEVATION_DEG = 0.5
CARVING_CLASS = np.ones(NUM_OCC_CLASSES, dtype=bool)
CARVING_CLASS[[DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN, OCC_FREE_CLASS]] = False
LIDAR_INTENSITY = np.linspace(10, 100, NUM_OCC_CLASSES).astype(np.float32)

_CENTRES_N3 = np.stack(np.meshgrid(XC, YC, ZC, indexing="ij"), axis=-1).reshape(-1, 3)


@dataclass
class _Projection:
    voxel: np.ndarray  # int32 voxel ids inside the view
    pixel: np.ndarray  # int32 pixel / bin id of each
    dist: np.ndarray  # float32 distance from the sensor origin


def _project_camera(cam: Camera) -> _Projection:
    rel = _CENTRES_N3 - np.asarray(cam.translation)
    pc = rel @ cam.rotation_ego_from_cam  # into the optical frame (R^T x)
    z = pc[:, 2]
    front = z > 0.05
    uvw = pc[front] @ cam.intrinsic.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    # a voxel whose centre projects just outside the image still shows its near half inside it:
    # accept centres within the voxel's own projected radius of the border
    radius = max(cam.intrinsic[0, 0], cam.intrinsic[1, 1]) * SURFACE_TOLERANCE_M / z[front]
    ok = (u >= -radius) & (u < cam.width + radius) & (v >= -radius) & (v < cam.height + radius)
    # the 2 x 2 block of pixel centres around the projected centre (index into the block-max image)
    i0 = np.clip(np.floor(u[ok] - 0.5), 0, cam.width - 2).astype(np.int64)
    j0 = np.clip(np.floor(v[ok] - 0.5), 0, cam.height - 2).astype(np.int64)
    vox = np.nonzero(front)[0][ok]
    return _Projection(vox.astype(np.int32), (j0 * (cam.width - 1) + i0).astype(np.int32),
                       np.linalg.norm(rel[vox], axis=1).astype(np.float32))


def _block_max(depth_HW: np.ndarray) -> np.ndarray:
    """Max depth over each 2 x 2 block of neighbouring pixels, flattened ((H-1) * (W-1),).

    A voxel centre falls between four pixel centres; the depth at its exact direction lies between
    theirs on smooth surfaces. Testing against the largest keeps grazing ground visible (a pixel
    centre's ray can hit the road a metre before the voxel centre's ray does); at silhouettes it
    admits at most one pixel's worth of voxels behind the edge."""
    return np.maximum(np.maximum(depth_HW[:-1, :-1], depth_HW[1:, :-1]),
                      np.maximum(depth_HW[:-1, 1:], depth_HW[1:, 1:])).ravel()


def _project_lidar(origin: np.ndarray) -> _Projection:
    rel = _CENTRES_N3 - origin
    dist = np.linalg.norm(rel, axis=1)
    elev = np.degrees(np.arcsin(rel[:, 2] / np.maximum(dist, 1e-6)))
    e0, e1 = LIDAR_ELEVATION_DEG
    beam = np.rint((elev - e0) / (e1 - e0) * (LIDAR_BEAMS - 1)).astype(np.int64)
    az = np.arctan2(rel[:, 1], rel[:, 0])
    abin = np.floor((az + np.pi) / (2 * np.pi) * LIDAR_AZIMUTH_BINS).astype(np.int64) % LIDAR_AZIMUTH_BINS
    ok = (beam >= 0) & (beam < LIDAR_BEAMS)
    vox = np.nonzero(ok)[0]
    return _Projection(vox.astype(np.int32), (beam[ok] * LIDAR_AZIMUTH_BINS + abin[ok]).astype(np.int32),
                       dist[ok].astype(np.float32))


@dataclass
class FrameObservation:
    images: list[np.ndarray]  # per camera (H, W, 3) uint8
    mask_camera: np.ndarray  # uint8 (X, Y, Z)
    mask_lidar: np.ndarray  # uint8 (X, Y, Z)
    camera_visible: np.ndarray  # bool (X, Y, Z): seen by a camera, lidar-observed or not
    lidar_points_N5: np.ndarray  # float32 x, y, z (lidar frame), intensity, ring
    lidar_hit_voxels: np.ndarray  # int64 voxel of every full-resolution lidar return
    # float64 (max instance id + 1,): each object's visible fraction in the cameras, occlusion by
    # other things only (visibility.py), indexed by instance id; None unless observe got instance_XYZ
    object_visibility: np.ndarray | None = None


@numba.njit(cache=True)
def _mark_visible(mask, voxel, pixel, dist, depth, tol):
    """mask[voxel[i]] = True where the voxel centre is in front of its pixel's first surface."""
    for i in range(voxel.shape[0]):
        if dist[i] < depth[pixel[i]] + tol:
            mask[voxel[i]] = True


def render_size(width: int, height: int) -> tuple[int, int]:
    factor = math.ceil(max(width, height) / RENDER_MAX_SIDE)
    return max(MIN_IMAGE_SIZE, round(width / factor)), max(MIN_IMAGE_SIZE, round(height / factor))


def _voxel_of(point: np.ndarray) -> int:
    ijk = np.floor((point - np.asarray(OCC_RANGE_MIN_M)) / OCC_VOXEL_SIZE_M).astype(np.int64)
    return int(np.ravel_multi_index(tuple(ijk), OCC_GRID_SHAPE))


def _rig_paths(rig: tuple[Camera, ...]) -> RayPaths:
    origins, dirs = [], []
    for cam in rig:
        o, d = camera_rays(cam)
        origins.append(np.broadcast_to(o, d.shape))
        dirs.append(d)
    return RayPaths.build(np.concatenate(origins), np.concatenate(dirs))


class SensorModel:
    def __init__(self, width: int, height: int | None = None) -> None:
        self.rig = make_rig(width, height)  # the written images' cameras
        self.render_wh = render_size(self.rig[0].width, self.rig[0].height)
        render_rig = make_rig(*self.render_wh)
        self.pixels_per_cam = self.render_wh[0] * self.render_wh[1]
        self.cam_paths = _rig_paths(render_rig)
        mask_rig = make_rig(MASK_IMAGE_SIZE)
        self.mask_pixels_per_cam = MASK_IMAGE_SIZE * MASK_IMAGE_SIZE
        square_mask_size = self.render_wh == (MASK_IMAGE_SIZE, MASK_IMAGE_SIZE)
        self.mask_paths = self.cam_paths if square_mask_size else _rig_paths(mask_rig)
        self.cam_proj = [_project_camera(cam) for cam in mask_rig]
        # the voxel each camera sits in is seen from inside (its centre may be behind the lens)
        self.cam_origin_voxels = np.array([_voxel_of(np.asarray(c.translation)) for c in mask_rig], dtype=np.int64)
        lo, ld, self.lidar_beam = lidar_rays()
        self.lidar_origin = lo
        self.lidar_paths = RayPaths.build(lo, ld)
        self.lidar_proj = _project_lidar(lo)
        d = self.cam_paths.dirs_R3
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ground = np.where(d[:, 2] < 0, (GROUND_TOP_Z - self.cam_paths.origins_R3[:, 2]) / d[:, 2], np.inf)
        self.ground_t = t_ground
        self.ground_xy_ego = self.cam_paths.origins_R3[:, :2] + d[:, :2] * np.where(np.isfinite(t_ground), t_ground, 0)[:, None]
        elev = d[:, 2]
        self.sky = SKY_HORIZON[None] + (SKY_TOP - SKY_HORIZON)[None] * np.clip(elev / 0.5, 0, 1)[:, None]
        sub = np.zeros((LIDAR_BEAMS, LIDAR_AZIMUTH_BINS), dtype=bool)
        sub[:: LIDAR_POINT_STRIDE[0], :: LIDAR_POINT_STRIDE[1]] = True
        self.lidar_subsample = sub.ravel()
        self.lidar_carves = ld[:, 2] <= math.sin(math.radians(CARVE_MAX_ELEVATION_DEG))

    def observe(self, semantics_XYZ: np.ndarray, layout: Layout, ego_pose: tuple[float, float, float],
                objects_XYZ: np.ndarray | None = None, instance_XYZ: np.ndarray | None = None,
                drawing: FrameDrawing | None = None) -> FrameObservation:
        """Images, masks and lidar of the geometry semantics_XYZ (voxelise's); objects_XYZ is the
        frame's occupancy.object_voxels (None: no annotated objects in it); with instance_XYZ (voxelise's
        instance grid) also each object's visibility; `drawing` adds what the images show beyond the
        voxels (world version 2's far field and sign / light faces; masks and lidar never see it)."""
        occ_flat = flat_with_sentinel(semantics_XYZ)
        hits = self.cam_paths.cast(occ_flat)
        images = self._shade(hits, occ_flat, layout, ego_pose, drawing)
        visible, mhits = self._camera_visible(hits, occ_flat)
        object_vis = None
        if instance_XYZ is not None:
            object_vis = object_visibility(instance_XYZ.ravel(), self.cam_proj, mhits.voxel_R, mhits.depth_R,
                                           MASK_IMAGE_SIZE, SURFACE_TOLERANCE_M)
        lid = self.lidar_paths.cast(occ_flat)
        observed, returns = self._lidar_observed(lid, occ_flat)
        seen = visible.copy()
        if objects_XYZ is not None:
            objects = _Objects.of(objects_XYZ)
            observed[objects.whole(returns)] = True
            seen[objects.whole(visible)] = True
        points = self._lidar_points(lid, occ_flat)
        return FrameObservation(
            images,
            (observed & seen).reshape(OCC_GRID_SHAPE).astype(np.uint8),
            observed.reshape(OCC_GRID_SHAPE).astype(np.uint8),
            visible.reshape(OCC_GRID_SHAPE),
            points,
            lid.voxel_R[lid.voxel_R >= 0],
            object_vis,
        )

    def _camera_visible(self, hits, occ_flat: np.ndarray) -> tuple[np.ndarray, Hits]:
        """(camera-visible voxels, flat bools; the mask rig's ray hits)."""
        mhits = hits if self.mask_paths is self.cam_paths else self.mask_paths.cast(occ_flat)
        visible = np.zeros(NUM_VOXELS, dtype=bool)
        for c, proj in enumerate(self.cam_proj):
            depth = mhits.depth_R[c * self.mask_pixels_per_cam : (c + 1) * self.mask_pixels_per_cam]
            depth = _block_max(depth.reshape(MASK_IMAGE_SIZE, MASK_IMAGE_SIZE))
            _mark_visible(visible, proj.voxel, proj.pixel, proj.dist, depth, SURFACE_TOLERANCE_M)
        visible[mhits.voxel_R[mhits.voxel_R >= 0]] = True
        visible[self.cam_origin_voxels] = True
        visible[hits.voxel_R[hits.voxel_R >= 0]] = True
        return visible, mhits

    def _lidar_observed(self, lid, occ_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(observed, the voxels holding a return), flat bools; objects are added by the caller."""
        hit = lid.voxel_R >= 0
        hit_class = np.where(hit, occ_flat[np.maximum(lid.voxel_R, 0)], OCC_FREE_CLASS)
        carved = np.zeros(NUM_VOXELS + 1, dtype=bool)
        self.lidar_paths.mark_traversed(lid, self.lidar_carves & CARVING_CLASS[hit_class], carved)
        surfaces = np.zeros(NUM_VOXELS, dtype=bool)
        _mark_visible(surfaces, self.lidar_proj.voxel, self.lidar_proj.pixel, self.lidar_proj.dist, lid.depth_R,
                      SURFACE_TOLERANCE_M)
        returns = np.zeros(NUM_VOXELS, dtype=bool)
        returns[lid.voxel_R[hit]] = True
        return carved[:NUM_VOXELS] | (surfaces & (occ_flat[:NUM_VOXELS] != OCC_FREE_CLASS)) | returns, returns

    def _lidar_points(self, lid, occ_flat: np.ndarray) -> np.ndarray:
        keep = (lid.voxel_R >= 0) & self.lidar_subsample
        d = self.lidar_paths.dirs_R3[keep]
        xyz_ego_axes = d * (lid.depth_R[keep] + 0.02)[:, None]
        xyz = xyz_ego_axes @ yaw_matrix(LIDAR_YAW_RAD)  # into the lidar's own axes (R^T x)
        inten = LIDAR_INTENSITY[occ_flat[lid.voxel_R[keep]]]
        ring = self.lidar_beam[keep].astype(np.float32)
        return np.column_stack([xyz.astype(np.float32), inten, ring]).astype(np.float32)

    def _shade(self, hits, occ_flat: np.ndarray, layout: Layout, ego_pose,
               drawing: FrameDrawing | None = None) -> list[np.ndarray]:
        cls = np.where(hits.voxel_R >= 0, occ_flat[np.maximum(hits.voxel_R, 0)], -1).astype(np.int64)
        face, depth, colours = hits.face_R, hits.depth_R, _COLOURS
        drawn_idx = drawn_row = np.zeros(0, dtype=np.int64)
        if drawing is not None:
            cls, face, depth, drawn_idx, drawn_row = self._draw_boxes(cls, face, depth, drawing)
            colours = np.vstack([_COLOURS, drawing.face_rgb_K3.astype(np.float32)]).astype(np.float32)
        # road paint and the ground beyond the grid, from the analytic layout at the ray's ground point
        ground_ray = np.isfinite(self.ground_t) & ((cls < 0) | (cls == DRIVEABLE))
        idx = np.nonzero(ground_ray)[0]
        gx, gy = ego_to_global_xy(ego_pose, self.ground_xy_ego[idx, 0], self.ground_xy_ego[idx, 1])
        override = np.full(len(idx), -1, dtype=np.int64)  # palette row to paint instead, -1 none
        beyond = cls[idx] < 0
        if beyond.any():
            override[beyond] = layout.ground_class(gx[beyond], gy[beyond])
        mark = layout.marking(gx, gy)
        for m, row in _MARK_ROWS.items():
            override[mark == m] = row
        idx, override = np.concatenate([idx, drawn_idx]), np.concatenate([override, drawn_row])
        rgb = _compose(cls, face, depth, self.ground_t, self.sky, idx, override, colours, FACE_SHADE,
                       HAZE, HAZE_DISTANCE_M)
        w, h = self.render_wh
        views = [rgb[c * self.pixels_per_cam : (c + 1) * self.pixels_per_cam].reshape(h, w, 3) for c in range(len(self.rig))]
        full = (self.rig[0].width, self.rig[0].height)
        if full == self.render_wh:
            return views
        return [np.asarray(Image.fromarray(v).resize(full, Image.BILINEAR)) for v in views]


    def _draw_boxes(self, cls, face, depth, drawing: FrameDrawing):
        """The far field and the faces over the voxel render (drawn_boxes): (cls, face, depth, the rays
        showing a face, their colour rows) with the drawn boxes in."""
        origins, dirs = self.cam_paths.origins_R3, self.cam_paths.dirs_R3
        floor = np.where(np.isfinite(self.ground_t), self.ground_t, np.inf)
        cls, face, depth = cls.copy(), face.copy(), depth.copy()
        # the far field can only show where the ray left the grid without a hit (a far box reaching
        # into the grid is voxelised there, and nearer voxels hide what lies beyond them)
        out = np.nonzero(cls < 0)[0]
        t, box, axis = first_hits(origins[out], dirs[out], drawing.far, floor[out])
        hit = out[box >= 0]
        cls[hit], face[hit], depth[hit] = drawing.far.row_N[box[box >= 0]], axis[box >= 0], t[box >= 0]
        limit = np.where(cls >= 0, depth + FACE_DEPTH_TOLERANCE_M, floor)
        t, box, _ = first_hits(origins, dirs, drawing.faces, limit)
        shown = np.nonzero(box >= 0)[0]
        cls[shown], depth[shown] = MANMADE, t[shown]
        return cls, face, depth, shown.astype(np.int64), len(_COLOURS) + drawing.faces.row_N[box[shown]]


@dataclass
class _Objects:
    """A frame's object voxels (occupancy.object_voxels), as flat voxel ids and their object ids."""

    voxel: np.ndarray  # int64
    owner: np.ndarray  # int32

    @classmethod
    def of(cls, objects_XYZ: np.ndarray) -> _Objects:
        flat = objects_XYZ.ravel()
        voxel = np.flatnonzero(flat)
        return cls(voxel, flat[voxel])

    def whole(self, marked: np.ndarray) -> np.ndarray:
        """Voxel ids of every object with a voxel where `marked` (flat bools) is set."""
        hit = np.zeros(int(self.owner.max(initial=0)) + 1, dtype=bool)
        hit[self.owner[marked[self.voxel]]] = True
        return self.voxel[hit[self.owner]]


# palette rows: the classes, then the paint colours
_COLOURS = np.vstack([PALETTE, np.array(list(MARK_COLOURS.values()), np.float32)]).astype(np.float32)
_MARK_ROWS = {m: len(PALETTE) + k for k, m in enumerate(MARK_COLOURS)}


@numba.njit(cache=True)
def _compose(cls, face, depth, ground_t, sky, override_idx, override_row, colours, face_shade, haze, haze_dist):
    """Per ray: class colour x face shading (or an override colour), fogged by distance; sky where
    nothing is hit and the ray never reaches the ground."""
    n = cls.shape[0]
    out = np.empty((n, 3), np.uint8)
    row = np.full(n, -1, np.int64)
    for k in range(override_idx.shape[0]):
        row[override_idx[k]] = override_row[k]
    for i in range(n):
        if cls[i] < 0 and not np.isfinite(ground_t[i]):
            for c in range(3):
                out[i, c] = np.uint8(min(max(sky[i, c], 0.0), 255.0))
            continue
        if row[i] >= 0:
            shade = 1.0
            src = row[i]
        else:
            shade = face_shade[face[i]]
            src = cls[i]
        d = depth[i] if cls[i] >= 0 else ground_t[i]
        fog = 1.0 - np.exp(-d / haze_dist)
        for c in range(3):
            v = colours[src, c] * shade * (1.0 - fog) + haze[c] * fog
            out[i, c] = np.uint8(min(max(v, 0.0), 255.0))
    return out
