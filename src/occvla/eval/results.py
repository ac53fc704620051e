"""What an evaluation produces: its output files' names, the frame counts and the result types. Apart
from evaluate.py so that the report (which renders them) and evaluate (which renders the report) do not
import each other."""

from __future__ import annotations

from dataclasses import dataclass, field

from occvla.metrics import (
    CollisionResult,
    MetaActionResult,
    OccupancyResult,
    PlanningL2Result,
    QAResult,
    to_scalars,
)

METRICS_FILE = "metrics.json"
PREDICTIONS_FILE = "predictions.jsonl"
REPORT_FILE = "report.md"
PICTURES_DIR = "pictures"


@dataclass(frozen=True)
class FrameCounts:
    """How many frames (and questions) each metric scored."""

    driving: int  # frames whose CoT prompt was run (every key frame, up to max_frames)
    occupancy: int  # Occ3D mIoU (0 when occupancy was not decoded)
    qa_frames: int  # frames with at least one scored question
    qa_questions: int
    planning: int  # planning L2 and collision, ST-P3 / VAD conventions: frames with all future waypoints
    planning_uniad: int  # planning L2 and collision, UniAD convention: every driving frame (missing waypoints masked)
    meta_action: int  # frames with a meta-action label


@dataclass
class EvalResults:
    planning_l2: PlanningL2Result
    collision: CollisionResult
    meta_action: MetaActionResult
    occupancy: OccupancyResult | None  # official: label resolution, camera mask
    occupancy_model_grid: OccupancyResult | None  # the model's grid vs the pooled label
    qa: QAResult | None
    num_frames: int
    num_questions: int
    frame_counts: FrameCounts
    seconds_per_frame: float  # predict() wall time per driving frame (batched)
    seconds_total: float
    pictures: list[dict[str, str]] = field(default_factory=list)  # per frame: kind -> path relative to out
    # The pictured frames' chains of thought: sample_token, prompt, generated text, gt_text (the target).
    examples: list[dict[str, str]] = field(default_factory=list)

    def scalars(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for result in (self.planning_l2, self.collision, self.meta_action, self.qa):
            if result is not None:
                out.update(to_scalars(result))
        if self.occupancy is not None:
            out.update(to_scalars(self.occupancy))
        if self.occupancy_model_grid is not None:
            out.update({f"model_grid_{k}": v for k, v in to_scalars(self.occupancy_model_grid).items()})
        return out
