"""The field's 0.5 m BEV raster collision check, as ST-P3's `PlanningMetric` does it (copied by UniAD
and VAD), re-derived here cell for cell in exact integer arithmetic.

Shape legend: B frames, T future waypoints, N agents, C cells of the ego footprint, 4 corners,
2 = (forward, right) metres in the BEV frame below.

The BEV frame is centred on the *current LIDAR_TOP position* (the reference frame of UniAD's and
VAD's trajectories and boxes), forward / right along the ego axes: a point (x, y) of the ego frame
(x forward, y left, rear axle) is (x - lidar_x, -(y - lidar_y)). (The lidar is mounted at -90 deg
yaw, x right and y forward; its calibration's sub-degree deviation from that is ignored.) ST-P3
itself draws its labels around the ego pose and warps each future frame's grid into the present
one; that variant is not reproduced.

The grid: 200 x 200 cells of 0.5 m over [-50, 50) m both ways; cell i spans
[-50 + 0.5 i, -50 + 0.5 (i + 1)) and the reference code's `bx` = -49.75 m is the centre of cell 0.

The ego footprint, once (skimage `polygon`): the axis-aligned 4.084 x 1.85 m box whose centre is
0.5 m *ahead of the trajectory point* (the lidar), i.e. corners (fwd, right) = (+-L/2 + 0.5, +-W/2)
mapped to grid coordinates g = (v - bx) / 0.5; skimage keeps the integer points (r, c) with
r_lo <= r < r_hi and c_lo <= c < c_hi (its even-odd test is half-open). For 4.084 x 1.85 m that
is rows 97..104 x columns 98..101: the 32 cells the reference code comments on. The box is never
rotated with the heading.

At waypoint t the footprint is shifted, not re-rasterised: cell (r, c) goes to
floor(r + fwd_t / 0.5), floor(c + right_t / 0.5) (the reference truncates with `astype(int32)`,
which is floor once clipped), clipped into the grid. VAD indexes its raster from the front, so its
rows are floor(200 - (r + fwd_t / 0.5)).

The agents (cv2 `fillPoly` on the box corners): each corner becomes the integer vertex
round((v + 50) / 0.5) (numpy's round-half-even), columns from `right`, rows from `fwd`
(VAD: round((50 - fwd) / 0.5)). `fillPoly` with integer vertices marks
  * the outline: each edge drawn by cv2's 8-connected Bresenham line, which walks the major axis
    from the edge's left end and puts the minor coordinate at round(k * d_minor / d_major),
    ties towards the left end;
  * the interior: on each row y, the spans between pairs of sorted edge crossings (edges own rows
    y_top <= y < y_bottom, even-odd), from ceil(left crossing) to floor(right crossing).
A step collides if any ego cell is a marked cell of any valid agent.

Not reproduced: cv2 clips an edge whose end lies outside the image before drawing it, which can
move outline cells next to the grid border; only agents 50 m away are concerned.
"""

from __future__ import annotations

import math

import torch

GRID_CELLS = 200  # per side
CELL_M = 0.5
GRID_HALF_EXTENT_M = 50.0
FIRST_CELL_CENTRE_M = -GRID_HALF_EXTENT_M + CELL_M / 2  # the reference code's `bx`
# The reference ego polygon's longitudinal corners are +-L/2 + 0.5: the box centre 0.5 m ahead of
# the trajectory point, which in UniAD and VAD is the lidar.
EGO_BOX_AHEAD_OF_LIDAR_M = 0.5


def ego_footprint_offsets(ego_length_m: float, ego_width_m: float) -> tuple[list[int], list[int]]:
    """(row offsets, column offsets) of the ego box at the BEV origin, skimage's half-open rule.

    The same float64 arithmetic as the reference ((v - bx) / dx), so boundary cases agree."""

    def cells(lo_m: float, hi_m: float) -> list[int]:
        lo, hi = (lo_m - FIRST_CELL_CENTRE_M) / CELL_M, (hi_m - FIRST_CELL_CENTRE_M) / CELL_M
        return [k for k in range(max(0, math.floor(lo)), math.ceil(hi) + 1) if lo <= k < hi]

    ahead = EGO_BOX_AHEAD_OF_LIDAR_M
    rows = cells(-ego_length_m / 2 + ahead, ego_length_m / 2 + ahead)
    cols = cells(-ego_width_m / 2, ego_width_m / 2)
    return rows, cols


def ego_cells(
    lidar_fr_BT2: torch.Tensor, ego_length_m: float, ego_width_m: float, rows_from_front: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(rows_BTC, cols_BTC) int64: the ego footprint with the lidar at each (forward, right) point."""
    rows, cols = ego_footprint_offsets(ego_length_m, ego_width_m)
    opts = dict(dtype=lidar_fr_BT2.dtype, device=lidar_fr_BT2.device)
    r_C = torch.tensor(rows, **opts).repeat_interleave(len(cols))
    c_C = torch.tensor(cols, **opts).repeat(len(rows))
    shifted_r = r_C + lidar_fr_BT2[..., :1] / CELL_M  # (B, T, C)
    if rows_from_front:
        shifted_r = GRID_CELLS - shifted_r
    shifted_c = c_C + lidar_fr_BT2[..., 1:] / CELL_M
    return (
        torch.floor(shifted_r).clamp(0, GRID_CELLS - 1).long(),
        torch.floor(shifted_c).clamp(0, GRID_CELLS - 1).long(),
    )


def polygon_vertices(corners_fr_42: torch.Tensor, rows_from_front: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(cols, rows) int64 (..., 4): box corners (forward, right) as the reference's rounded vertices."""
    fwd, right = corners_fr_42[..., 0], corners_fr_42[..., 1]
    row_m = -fwd if rows_from_front else fwd

    def to_grid(v: torch.Tensor) -> torch.Tensor:
        # (v - bx + dx / 2) / dx in the reference; torch.round is half-to-even like np.round.
        return torch.round((v - FIRST_CELL_CENTRE_M + CELL_M / 2) / CELL_M).long()

    return to_grid(right), to_grid(row_m)


def _ceil_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    return -torch.div(-num, den, rounding_mode="floor")


def _on_bresenham_line(x, y, x0, y0, x1, y1) -> torch.Tensor:
    """Pixel (x, y) is drawn by cv2's 8-connected line from (x0, y0) to (x1, y1) (broadcast ints)."""
    swap = x0 > x1  # cv2 draws left to right
    x0, x1 = torch.where(swap, x1, x0), torch.where(swap, x0, x1)
    y0, y1 = torch.where(swap, y1, y0), torch.where(swap, y0, y1)
    dx, dy = x1 - x0, y1 - y0
    ady, sy = dy.abs(), torch.sign(dy)
    # x-major (dx >= |dy|): step k = x - x0, minor offset round-half-down(k |dy| / dx).
    k = x - x0
    m = _ceil_div(2 * k * ady - dx, (2 * dx).clamp(min=1))
    on_x_major = (k >= 0) & (k <= dx) & (y == y0 + sy * m)
    # y-major: step j along sign(dy), x offset round-half-down(j dx / |dy|).
    j = (y - y0) * sy
    mx = _ceil_div(2 * j * dx - ady, (2 * ady).clamp(min=1))
    on_y_major = (j >= 0) & (j <= ady) & (x == x0 + mx)
    return torch.where(dx >= ady, on_x_major, on_y_major)


def cells_in_polygons(
    col_BTC: torch.Tensor, row_BTC: torch.Tensor, vcol_BTN4: torch.Tensor, vrow_BTN4: torch.Tensor
) -> torch.Tensor:
    """(B, T, N, C) bool: cell (row, col) is marked by cv2.fillPoly of agent n's integer vertices."""
    x, y = col_BTC.unsqueeze(2), row_BTC.unsqueeze(2)  # (B, T, 1, C)
    left_crossings = torch.zeros(torch.broadcast_shapes(x.shape, vcol_BTN4.shape[:-1] + (1,)),
                                 dtype=torch.int64, device=x.device)
    on_boundary = torch.zeros_like(left_crossings, dtype=torch.bool)
    for e in range(4):
        x0, y0 = vcol_BTN4[..., e:e + 1], vrow_BTN4[..., e:e + 1]  # (B, T, N, 1)
        x1, y1 = vcol_BTN4[..., (e + 1) % 4:(e + 1) % 4 + 1], vrow_BTN4[..., (e + 1) % 4:(e + 1) % 4 + 1]
        # Interior: the edge owns rows top <= y < bottom; its crossing x_e compared with x exactly:
        # sign(x_e - x) = sign((x_top - x) (y_bot - y_top) + (y - y_top) (x_bot - x_top)).
        top_is_0 = y0 < y1
        xt, yt = torch.where(top_is_0, x0, x1), torch.where(top_is_0, y0, y1)
        xb, yb = torch.where(top_is_0, x1, x0), torch.where(top_is_0, y1, y0)
        active = (y0 != y1) & (yt <= y) & (y < yb)
        crossing_minus_x = (xt - x) * (yb - yt) + (y - yt) * (xb - xt)
        left_crossings = left_crossings + (active & (crossing_minus_x < 0)).long()
        on_boundary = on_boundary | (active & (crossing_minus_x == 0)) | _on_bresenham_line(x, y, x0, y0, x1, y1)
    return on_boundary | (left_crossings % 2 == 1)


def raster_collisions(
    lidar_fr_BT2: torch.Tensor,
    agent_corners_fr_BTN42: torch.Tensor,
    agent_valid_BTN: torch.Tensor,
    ego_length_m: float,
    ego_width_m: float,
    rows_from_front: bool,
) -> torch.Tensor:
    """(B, T) bool: an ego footprint cell is a marked cell of a valid agent at step t."""
    rows, cols = ego_cells(lidar_fr_BT2, ego_length_m, ego_width_m, rows_from_front)
    vcol, vrow = polygon_vertices(agent_corners_fr_BTN42, rows_from_front)
    hit_BTNC = cells_in_polygons(cols, rows, vcol, vrow) & agent_valid_BTN.unsqueeze(-1)
    return hit_BTNC.any(dim=-1).any(dim=-1)
