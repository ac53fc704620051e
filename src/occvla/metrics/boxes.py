"""Oriented 2D boxes in the ground plane: corners, exact overlap (separating axes), headings.

Shape legend: ... any leading axes, 4 corners, 2 = (x, y) metres. A box is given by its centre,
length (along its heading), width and yaw (radians, counter-clockwise from +x).
"""

from __future__ import annotations

import torch

# Unit-square corners, counter-clockwise, in (along-heading, across-heading) half-extent units.
_CORNER_SIGNS_42 = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


def box_corners(
    center_2: torch.Tensor, length: torch.Tensor, width: torch.Tensor, yaw: torch.Tensor
) -> torch.Tensor:
    """Corners (..., 4, 2) of boxes with centres (..., 2) and length/width/yaw (...)."""
    signs_42 = torch.tensor(_CORNER_SIGNS_42, dtype=center_2.dtype, device=center_2.device)
    local_42 = signs_42 * torch.stack([length, width], dim=-1).unsqueeze(-2) / 2  # (..., 4, 2)
    cos, sin = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)
    x = local_42[..., 0] * cos - local_42[..., 1] * sin
    y = local_42[..., 0] * sin + local_42[..., 1] * cos
    return torch.stack([x, y], dim=-1) + center_2.unsqueeze(-2)


def _edge_normals(corners_42: torch.Tensor) -> torch.Tensor:
    """The two distinct edge normals (..., 2, 2) of rectangles; a rectangle has only two."""
    edges = corners_42[..., 1:3, :] - corners_42[..., 0:2, :]
    return torch.stack([-edges[..., 1], edges[..., 0]], dim=-1)


def boxes_overlap(corners_a_42: torch.Tensor, corners_b_42: torch.Tensor) -> torch.Tensor:
    """True where rectangles a and b (broadcastable (..., 4, 2)) share interior area.

    Separating-axis test: two convex polygons are disjoint iff their projections onto one of their
    edge normals are disjoint. Touching boundaries (zero-area contact) do not count as overlap.
    """
    a, b = torch.broadcast_tensors(corners_a_42, corners_b_42)
    axes_K2 = torch.cat([_edge_normals(a), _edge_normals(b)], dim=-2)  # (..., 4 axes, 2)
    proj_a = torch.einsum("...kd,...cd->...kc", axes_K2, a)  # (..., 4 axes, 4 corners)
    proj_b = torch.einsum("...kd,...cd->...kc", axes_K2, b)
    separated_K = (proj_a.amax(-1) <= proj_b.amin(-1)) | (proj_b.amax(-1) <= proj_a.amin(-1))
    return ~separated_K.any(dim=-1)


def headings_from_trajectory(
    traj_BT2: torch.Tensor, min_motion_m: float, initial_yaw: float = 0.0
) -> torch.Tensor:
    """Yaw (B, T) of the vehicle at each waypoint: the direction of the step that reached it.

    The step into waypoint t is p_t - p_{t-1}, with p_0 the ego origin (the current ego frame, yaw
    0 = x forward). A step shorter than `min_motion_m` (standing still) has no direction, so the
    previous yaw is kept.
    """
    B, T, _ = traj_BT2.shape
    origin_B12 = torch.zeros(B, 1, 2, dtype=traj_BT2.dtype, device=traj_BT2.device)
    steps_BT2 = torch.diff(torch.cat([origin_B12, traj_BT2], dim=1), dim=1)
    step_yaw_BT = torch.atan2(steps_BT2[..., 1], steps_BT2[..., 0])
    moving_BT = torch.linalg.vector_norm(steps_BT2, dim=-1) >= min_motion_m
    yaws = []
    previous_B = torch.full((B,), initial_yaw, dtype=traj_BT2.dtype, device=traj_BT2.device)
    for t in range(T):  # T = 6: a loop over steps is cheaper than a scan trick and reads plainly
        previous_B = torch.where(moving_BT[:, t], step_yaw_BT[:, t], previous_B)
        yaws.append(previous_B)
    return torch.stack(yaws, dim=1)
