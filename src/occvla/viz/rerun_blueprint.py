"""The default layout (a Rerun blueprint) a recording file carries, so `rerun FILE.rrd` opens on the
scene rather than on Rerun's automatic grid (which gives the 3D view one small cell among a dozen and
an eye fitted to the whole Occ3D slab, so the boxes, voxels and frusta in it cannot be seen).

    +------------------------------------------+-------------------+
    | world (3D), the eye behind and above the | meta action       |
    | ego vehicle, looking ahead of it         | chain of thought  |
    +------------------------------------------+ (target)          |
    | front-left   front    front-right        |                   |
    | back-left    back     back-right         | metrics (plots)   |
    +------------------------------------------+-------------------+

The blueprint and selection panels start collapsed; every view can still be changed in the viewer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from occvla.viz import rerun_layers as layers
from occvla.viz.rerun_recording import import_rerun

# The surround rig in reading order: the front row, then the back row as if seen from behind the car.
CAMERA_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
CAMERAS_PER_ROW = 3
# The eye, in the ego frame (x forward, y left, z up, metres): behind and above the car, looking at a
# point ahead of it, so the annotated objects and the voxels in front of the ego fill the view.
EYE_IN_EGO_M = (-22.0, 0.0, 16.0)
LOOK_TARGET_IN_EGO_M = (10.0, 0.0, 0.0)
# Shares of the window: the 3D view over the cameras, the scene column beside the text and plots.
WORLD_OVER_CAMERAS = (3, 2)
SCENE_BESIDE_TEXT = (3, 1)


def _rotate(rotation_wxyz: Sequence[float], vector: Sequence[float]) -> np.ndarray:
    """`vector` rotated by the unit quaternion (w, x, y, z)."""
    w, x, y, z = rotation_wxyz
    q = np.array([x, y, z], dtype=np.float64)
    v = np.asarray(vector, dtype=np.float64)
    return v + 2.0 * np.cross(q, np.cross(q, v) + w * v)


def ego_eye(translation: Sequence[float], rotation_wxyz: Sequence[float]):
    """The 3D view's eye for an ego at this world pose (EyeControls3D, world coordinates)."""
    rrb = import_rerun().blueprint
    origin = np.asarray(translation, dtype=np.float64)
    return rrb.EyeControls3D(position=(origin + _rotate(rotation_wxyz, EYE_IN_EGO_M)).tolist(),
                             look_target=(origin + _rotate(rotation_wxyz, LOOK_TARGET_IN_EGO_M)).tolist(),
                             eye_up=[0.0, 0.0, 1.0])


def _camera_rows(camera_names: Sequence[str]):
    rrb = import_rerun().blueprint
    known = [n for n in CAMERA_ORDER if n in camera_names]
    ordered = known + sorted(n for n in camera_names if n not in CAMERA_ORDER)
    views = [rrb.Spatial2DView(origin=layers.camera_entity(n), name=n) for n in ordered]
    return [rrb.Horizontal(*views[i:i + CAMERAS_PER_ROW]) for i in range(0, len(views), CAMERAS_PER_ROW)]


def recording_blueprint(camera_names: Sequence[str], text_names: Sequence[str], eye=None,
                        hidden: Sequence[str] = (), text_logs: Sequence[str] = ()):
    """The layout above: the `world` 3D view (without the entities in `hidden`; `eye` from ego_eye,
    or None for Rerun's own), one 2D view per camera, a text view per `text/<name>` document, a text
    log view per `text/<name>` log and one plot of every `metrics/*` series."""
    rrb = import_rerun().blueprint
    contents = ["+ $origin/**", *(f"- {path}" for path in hidden)]
    world = rrb.Spatial3DView(origin=layers.WORLD, contents=contents, name="world", eye_controls=eye)
    rows = _camera_rows(camera_names)
    scene = rrb.Vertical(world, *rows, row_shares=[WORLD_OVER_CAMERAS[0], *[WORLD_OVER_CAMERAS[1] / len(rows)] * len(rows)])
    texts = [rrb.TextDocumentView(origin=f"{layers.TEXT}/{name}", name=name) for name in text_names]
    logs = [rrb.TextLogView(origin=f"{layers.TEXT}/{name}", name=name) for name in text_logs]
    side = rrb.Vertical(*texts, *logs, rrb.TimeSeriesView(origin=layers.METRICS, name="metrics"))
    return rrb.Blueprint(rrb.Horizontal(scene, side, column_shares=list(SCENE_BESIDE_TEXT)),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"), auto_views=False)
