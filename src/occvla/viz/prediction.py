"""A prediction beside its ground truth in bird's-eye view: the Occ3D label (camera mask dimmed) with
the ego history, the true and the predicted trajectory and both meta actions, next to the predicted
occupancy with the same trajectories. Shape legend: X/Y/Z an occupancy grid, T horizon."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from occvla.atomic_write import hidden_temp, write_file_atomic  # noqa: E402
from occvla.constants import OCC_FREE_CLASS  # noqa: E402
from occvla.core.meta_action import MetaAction  # noqa: E402
from occvla.viz.bev import class_legend_handles, draw_bev  # noqa: E402

PANEL_SIZE_IN = 5.0
LEGEND_WIDTH_IN = 1.6
LEFT_MARGIN_IN = 0.8  # room for the y-axis label
DPI = 110
TEXT_WRAP_CHARS = 110  # the generated CoT under the panels, wrapped to the figure width
MAX_TEXT_LINES = 4


@dataclass(frozen=True)
class FramePrediction:
    """Everything one BEV comparison draws (numpy, ego frame, metres)."""

    title: str
    gt_occ_XYZ: np.ndarray | None  # label resolution class ids; None when there is no label (raw images)
    gt_mask_XYZ: np.ndarray | None  # camera mask of the label (dimmed outside)
    pred_occ_XYZ: np.ndarray | None  # model-grid class ids; None when occupancy was not decoded
    history_T2: np.ndarray
    future_T2: np.ndarray | None  # None when there is no label (raw images)
    future_valid_T: np.ndarray | None
    predicted_T2: np.ndarray
    gt_action: MetaAction | None  # None when there is no label (raw images)
    predicted_action: MetaAction
    generated_text: str = ""


def save_figure_atomic(fig, path: Path) -> Path:
    """savefig to a temp name in the same folder, then rename: a half-written PNG never has the name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_file_atomic(path, lambda tmp: fig.savefig(tmp, format="png"),
                             tmp=hidden_temp(path, "partial", pid=False))


def _wrapped(text: str) -> str:
    # An undertrained model generates arbitrary bytes: draw control characters as a visible "?".
    text = "".join(c if c.isprintable() or c.isspace() else "?" for c in text)
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > TEXT_WRAP_CHARS:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    if line:
        lines.append(line)
    if len(lines) > MAX_TEXT_LINES:
        lines = lines[:MAX_TEXT_LINES - 1] + [lines[MAX_TEXT_LINES - 1] + " ..."]
    return "\n".join(lines)


def render_prediction_bev(frame: FramePrediction, path: Path) -> Path:
    """Panels ground truth | prediction (each only when given) and a class legend; returns `path`."""
    panels = [(occ, mask, title) for occ, mask, title in (
        (frame.gt_occ_XYZ, frame.gt_mask_XYZ, "ground-truth occupancy (Occ3D label)"),
        (frame.pred_occ_XYZ, None, "predicted occupancy (model grid)"),
    ) if occ is not None]
    if not panels:
        raise ValueError(f"{frame.title}: nothing to draw (neither ground-truth nor predicted occupancy)")
    fig, axes = plt.subplots(1, len(panels), dpi=DPI, squeeze=False,
                             figsize=(PANEL_SIZE_IN * len(panels) + LEGEND_WIDTH_IN, PANEL_SIZE_IN + 1.2))
    trajectories = dict(history_T2=frame.history_T2, future_T2=frame.future_T2,
                        future_valid_T=frame.future_valid_T, predicted_T2=frame.predicted_T2)
    present: set[int] = set()
    for i, (occ, mask, title) in enumerate(panels):
        draw_bev(axes[0, i], occ, mask, meta_action=frame.gt_action, predicted_meta_action=frame.predicted_action,
                 title=title, legend=i == 0, **trajectories)
        present |= set(np.unique(occ).tolist())
    present.discard(OCC_FREE_CLASS)
    fig.legend(handles=class_legend_handles(present), loc="center right", fontsize=7)
    fig.suptitle(frame.title, fontsize=10)
    if frame.generated_text:
        fig.text(0.01, 0.01, _wrapped("generated: " + frame.generated_text), fontsize=7, va="bottom",
                 family="monospace")
    fig.subplots_adjust(left=LEFT_MARGIN_IN / fig.get_figwidth(), right=1 - LEGEND_WIDTH_IN / fig.get_figwidth(), bottom=0.2, top=0.9,
                        wspace=0.25)
    try:
        return save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
