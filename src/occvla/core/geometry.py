"""Rigid transforms between the global frame and the ego frame (x forward, y left, z up, metres).

nuScenes stores rotations as unit quaternions [w, x, y, z]; a pose maps ego coordinates to global:
p_global = R @ p_ego + t. Shape legend: N points, T time steps.
"""

from __future__ import annotations

import math

import numpy as np


def quaternion_to_matrix(q_wxyz) -> np.ndarray:
    w, x, y, z = (float(v) for v in q_wxyz)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not norm > 0.0 or not math.isfinite(norm):
        raise ValueError(f"quaternion {list(q_wxyz)} has no finite non-zero norm")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of_matrix(rotation_33: np.ndarray) -> float:
    """Heading of the x axis in the x-y plane, radians in (-pi, pi]."""
    return math.atan2(rotation_33[1, 0], rotation_33[0, 0])


def global_to_ego(points_N3: np.ndarray, ego_rotation_33: np.ndarray, ego_translation_3: np.ndarray) -> np.ndarray:
    """p_ego = R^T (p_global - t), row-vector form."""
    return (np.asarray(points_N3, dtype=np.float64) - ego_translation_3) @ ego_rotation_33


def wrap_angle(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))
