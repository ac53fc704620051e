"""Dataset conventions shared by every layer (nuScenes, Occ3D-nuScenes, NuScenes-QA).

Ego frame: x forward, y left, z up, metres. Key frames are 2 Hz.
"""

from __future__ import annotations

# --- Time ------------------------------------------------------------------------------------
KEYFRAME_DT_S = 0.5  # nuScenes key frames are annotated at 2 Hz
HISTORY_STEPS = 4  # 2 s of ego history: t = -2.0, -1.5, -1.0, -0.5 s (oldest first)
FUTURE_STEPS = 6  # 3 s of future: t = +0.5 ... +3.0 s
# "1s / 2s / 3s" planning horizons are future waypoints 2, 4, 6 (1-based).
PLANNING_HORIZON_WAYPOINTS = {"1s": 2, "2s": 4, "3s": 6}

# --- Ego vehicle (nuScenes Renault Zoe, as used by ST-P3 / UniAD collision checks) ------------
EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85

# --- Cameras ---------------------------------------------------------------------------------
# The fixed view order of every tensor with a V (views) axis.
CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
NUM_VIEWS = len(CAMERA_NAMES)

# --- Occ3D-nuScenes grid ---------------------------------------------------------------------
OCC_GRID_SHAPE: tuple[int, int, int] = (200, 200, 16)  # index order (x, y, z)
OCC_VOXEL_SIZE_M = 0.4
OCC_RANGE_MIN_M: tuple[float, float, float] = (-40.0, -40.0, -1.0)
OCC_RANGE_MAX_M: tuple[float, float, float] = (40.0, 40.0, 5.4)
# voxel centre = index * voxel_size + voxel_size / 2 + range_min

OCC_CLASS_NAMES: tuple[str, ...] = (
    "others",
    "barrier",
    "bicycle",
    "bus",
    "car",
    "construction_vehicle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "trailer",
    "truck",
    "driveable_surface",
    "other_flat",
    "sidewalk",
    "terrain",
    "manmade",
    "vegetation",
    "free",
)
NUM_OCC_CLASSES = len(OCC_CLASS_NAMES)  # 18
OCC_FREE_CLASS = OCC_CLASS_NAMES.index("free")  # 17: also what unobserved voxels are stored as
# Official Occ3D mIoU averages classes 0..16 ("others" included, "free" excluded).
OCC_MIOU_CLASSES: tuple[int, ...] = tuple(range(OCC_FREE_CLASS))
