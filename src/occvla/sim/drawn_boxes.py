"""What the cameras draw beyond the voxel grid, and in colours the labels do not hold.

The renderer casts rays through the 80 x 80 m occupancy grid only; without more, a camera shows
nothing past ~38 m but ground paint, while the causal ego reacts to lights, signs, leads and
pedestrians up to 80 m ahead (world review, section 3). Two kinds of analytic boxes are drawn on top
of the voxel render, each only where it is nearer than what the ray already hit:

- the far field: every structure and agent box within FAR_RANGE_M that is not wholly inside the
  grid, in its class colour and face shading (a box straddling the edge shows its voxels inside and
  its analytic part outside);
- faces: sign faces and light heads in their own colour (a speed limit's code, a stop sign's red, the
  light's current state), image-only: the labels hold them as manmade voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from occvla.constants import OCC_RANGE_MAX_M, OCC_RANGE_MIN_M
from occvla.sim.occupancy import Box, global_to_ego_xy
from occvla.sim.scene_sim import SceneSim, frame_boxes
from occvla.sim.traffic_control import FaceBox, face_colour, furniture

FAR_RANGE_M = 120.0  # boxes farther than this from the ego are not drawn (fog hides them anyway)
FACE_DEPTH_TOLERANCE_M = 0.6  # a face wins over the voxel it is labelled as (same surface, voxel-sized)


@dataclass(frozen=True)
class DrawnBoxes:
    """Boxes in the ego frame: centre (N, 3), yaw (N,), half extents (N, 3), colour row (N,) into
    the renderer's colour table."""

    centre_N3: np.ndarray
    yaw_N: np.ndarray
    half_N3: np.ndarray
    row_N: np.ndarray

    @classmethod
    def empty(cls) -> DrawnBoxes:
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.yaw_N)


def to_ego(boxes: list[Box], ego_pose: tuple[float, float, float], rows: list[int]) -> DrawnBoxes:
    """Global boxes -> the ego frame (z unchanged: the ego frame's z is the global z here)."""
    if not boxes:
        return DrawnBoxes.empty()
    cx = np.array([b.cx for b in boxes])
    cy = np.array([b.cy for b in boxes])
    ex, ey = global_to_ego_xy(ego_pose, cx, cy)
    z0 = np.array([b.z0 for b in boxes])
    z1 = np.array([b.z1 for b in boxes])
    centre = np.stack([ex, ey, (z0 + z1) / 2], axis=1)
    half = np.stack([np.array([b.length for b in boxes]) / 2, np.array([b.width for b in boxes]) / 2,
                     (z1 - z0) / 2], axis=1)
    yaw = np.array([b.yaw for b in boxes]) - ego_pose[2]
    return DrawnBoxes(centre, yaw, half, np.asarray(rows, dtype=np.int64))


def far_field(boxes: list[Box], ego_pose: tuple[float, float, float]) -> DrawnBoxes:
    """The frame's boxes (frame_boxes) that reach outside the grid, within FAR_RANGE_M; each drawn
    in its class's palette row."""
    drawn = to_ego(boxes, ego_pose, [b.cls for b in boxes])
    if not len(drawn):
        return drawn
    reach = np.hypot(drawn.half_N3[:, 0], drawn.half_N3[:, 1])  # a yaw-free bound of the footprint
    x, y = drawn.centre_N3[:, 0], drawn.centre_N3[:, 1]
    inside = ((x - reach > OCC_RANGE_MIN_M[0]) & (x + reach < OCC_RANGE_MAX_M[0])
              & (y - reach > OCC_RANGE_MIN_M[1]) & (y + reach < OCC_RANGE_MAX_M[1]))
    near = np.hypot(x, y) - reach < FAR_RANGE_M
    keep = ~inside & near
    return DrawnBoxes(drawn.centre_N3[keep], drawn.yaw_N[keep], drawn.half_N3[keep], drawn.row_N[keep])


@dataclass(frozen=True)
class FrameDrawing:
    """What a frame's images show beyond the voxels: far-field boxes (rows: palette classes) and
    faces (rows: into face_rgb_K3, the faces' colours at this frame)."""

    far: DrawnBoxes
    faces: DrawnBoxes
    face_rgb_K3: np.ndarray


def _face_boxes(faces: tuple[FaceBox, ...]) -> list[Box]:
    return [Box(f.cx, f.cy, 0.0, f.side_x, f.side_y, f.z0, f.z1, 0, 0) for f in faces]


def frame_drawing(sim: SceneSim, frame: int) -> FrameDrawing | None:
    """A world version 2 frame's drawing (version 1 draws nothing beyond its voxels, as it always did)."""
    if sim.world_version < 2 or sim.controls is None:
        return None
    pose = sim.ego_poses[frame]
    _, faces = furniture(sim.controls, sim.layout.road_right_y)
    light = None if sim.light_states is None else sim.light_states[frame]
    rgb = np.array([face_colour(f, light) for f in faces], dtype=np.float32).reshape(-1, 3)
    drawn_faces = to_ego(_face_boxes(faces), pose, list(range(len(faces))))
    return FrameDrawing(far_field(frame_boxes(sim, frame), pose), drawn_faces, rgb)


@numba.njit(cache=True)
def _first_box_hits(origins, dirs, centre, yaw, half, t_limit, t_out, box_out, axis_out):
    """Per ray, the nearest box entry before t_limit[r] (slab test in the box's frame); writes the
    distance, the box and the entry face's axis (0 x, 1 y, 2 z) where one is found."""
    n_box = centre.shape[0]
    for r in range(origins.shape[0]):
        best = t_limit[r]
        found = -1
        best_axis = 0
        for b in range(n_box):
            c, s = math.cos(yaw[b]), math.sin(yaw[b])
            px, py = origins[r, 0] - centre[b, 0], origins[r, 1] - centre[b, 1]
            o = (c * px + s * py, -s * px + c * py, origins[r, 2] - centre[b, 2])
            d = (c * dirs[r, 0] + s * dirs[r, 1], -s * dirs[r, 0] + c * dirs[r, 1], dirs[r, 2])
            t0, t1, axis = 0.0, best, -1
            ok = True
            for k in range(3):
                if abs(d[k]) < 1e-12:
                    if abs(o[k]) > half[b, k]:
                        ok = False
                        break
                    continue
                ta = (-half[b, k] - o[k]) / d[k]
                tb = (half[b, k] - o[k]) / d[k]
                if ta > tb:
                    ta, tb = tb, ta
                if ta > t0:
                    t0, axis = ta, k
                if tb < t1:
                    t1 = tb
                if t0 > t1:
                    ok = False
                    break
            if ok and axis >= 0 and t0 < best:
                best, found, best_axis = t0, b, axis
        if found >= 0:
            t_out[r] = best
            box_out[r] = found
            axis_out[r] = best_axis


def first_hits(origins_R3: np.ndarray, dirs_R3: np.ndarray, boxes: DrawnBoxes,
               t_limit_R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance, box index or -1, entry axis) of every ray's nearest box nearer than t_limit_R."""
    n = len(dirs_R3)
    t = np.full(n, np.inf)
    box = np.full(n, -1, dtype=np.int64)
    axis = np.zeros(n, dtype=np.int64)
    if len(boxes):
        _first_box_hits(np.ascontiguousarray(origins_R3, dtype=np.float64), np.ascontiguousarray(dirs_R3, dtype=np.float64),
                        np.ascontiguousarray(boxes.centre_N3, dtype=np.float64), np.ascontiguousarray(boxes.yaw_N, dtype=np.float64),
                        np.ascontiguousarray(boxes.half_N3, dtype=np.float64), np.ascontiguousarray(t_limit_R, dtype=np.float64),
                        t, box, axis)
    return t, box, axis
