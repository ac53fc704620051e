"""A prepared frame's ground-truth BEV on a matplotlib figure: its occupancy label, ego history and true
future, meta action, the annotated boxes over the voxels (a by-eye check that annotations and occupancy
agree) and a legend of the classes present. `occvla viz` saves it; `occvla review` serves it."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from occvla.constants import OCC_FREE_CLASS
from occvla.data.occ3d import Occ3DLabel
from occvla.data.records import FrameRecord
from occvla.viz.bev import class_legend_handles, draw_bev, draw_boxes


def draw_frame_bev(fig: Figure, ax: Axes, record: FrameRecord, label: Occ3DLabel, title: str) -> None:
    draw_bev(
        ax, label.semantics_XYZ, label.mask_camera_XYZ,
        history_T2=np.asarray(record.ego_history)[np.asarray(record.history_valid)],
        future_T2=np.asarray(record.ego_future),
        future_valid_T=np.asarray(record.future_valid), meta_action=record.meta_action,
        title=title,
    )
    objects = [o for o in record.objects if o.detection_name is not None]
    draw_boxes(ax, [o.center_xyz[:2] for o in objects], [o.yaw for o in objects],
               [o.size_lwh[:2] for o in objects], color="yellow")
    present = [c for c in np.unique(label.semantics_XYZ) if c != OCC_FREE_CLASS]
    fig.legend(handles=class_legend_handles(present), loc="center right", fontsize=7)
