"""A frame's ground-truth BEV as PNG bytes, drawn in memory with occvla.viz's BEV (the picture `occvla viz`
writes: occupancy, ego history and future, the meta action, the annotated boxes).

matplotlib's Figure objects are used without pyplot (pyplot keeps global state that threads of one
server would share), and a lock serialises the drawing itself, which is not documented thread-safe.
"""

from __future__ import annotations

import io
import threading
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from occvla.data.occ3d import load_occ3d_label
from occvla.data.records import FrameRecord, SplitIndex
from occvla.viz.frame_bev import draw_frame_bev

BEV_FIGSIZE_IN = (5.6, 5.0)
BEV_DPI = 100
_DRAW_LOCK = threading.Lock()


def render_bev_png(index: SplitIndex, record: FrameRecord) -> bytes:
    label = load_occ3d_label(Path(index.occ3d_root) / record.occ_path)
    with _DRAW_LOCK:
        fig = Figure(figsize=BEV_FIGSIZE_IN, dpi=BEV_DPI)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        draw_frame_bev(fig, ax, record, label, title=f"{record.scene_name} frame {record.frame_index}")
        fig.subplots_adjust(left=0.02, right=0.74, top=0.92, bottom=0.06)
        out = io.BytesIO()
        fig.savefig(out, format="png")
    return out.getvalue()
