"""The Markdown report of one evaluation: tables shaped like the paper's Tables 1, 3, 4 and 5, the
Occ3D occupancy table and the pictures. `report_tables` renders each table; this file arranges them."""

from __future__ import annotations

from pathlib import Path

from occvla.constants import FUTURE_STEPS
from occvla.eval.report_tables import (
    PlanningEntry,
    ReportRow,
    meta_action_confusion_table,
    meta_action_table,
    occupancy_table,
    planning_table,
    qa_table,
)
from occvla.eval.results import EvalResults, FrameCounts
from occvla.eval.trained_model import TrainedModel, trained_with_occupancy

CHECK, CROSS, UNKNOWN = "✓", "✗", "?"
# Headings the demo test looks for: every table and picture section of the report.
SECTION_TABLE1 = "## Table 1: planning (L2 and collision rate)"
SECTION_TABLE3 = "## Table 3: NuScenes-QA accuracy"
SECTION_TABLE4 = "## Table 4: meta-action accuracy"
SECTION_TABLE5 = "## Table 5: planning with / without ego history"
SECTION_OCC = "## Occupancy (Occ3D mIoU)"
SECTION_PICTURES = "## Pictures"
SECTION_COT = "## Generated chains of thought"
REPORT_SECTIONS = (SECTION_TABLE1, SECTION_TABLE3, SECTION_TABLE4, SECTION_TABLE5, SECTION_OCC, SECTION_PICTURES,
                   SECTION_COT)
PICTURE_CAPTIONS = {
    "views": "the 6 camera views",
    "bev": "BEV: ground truth | prediction, with history (white), true future (cyan), predicted (orange)",
    "voxels3d": "3D rendering of the predicted occupancy",
}


def _mark(flag: bool | None) -> str:
    return UNKNOWN if flag is None else CHECK if flag else CROSS


def render_eval_report(results: EvalResults, trained: TrainedModel, split_dir: Path, title: str,
                       picture_prefix: str = "", heading_level_offset: int = 0) -> str:
    """`picture_prefix` is prepended to picture paths (relative to the eval folder) when the report
    is embedded in a document elsewhere (the demo's run directory)."""
    config = trained.config
    method = f"OccVLA ({trained.train_config.get('model_preset', '?')}, step {trained.step})"
    planning = PlanningEntry(l2=results.planning_l2, collision=results.collision)
    shift = "#" * heading_level_offset
    lines = [
        f"{shift}# {title}",
        "",
        f"- checkpoint: `{trained.checkpoint}`",
        f"- split: `{split_dir}` ({results.num_frames} driving frames, {results.num_questions} QA questions)",
        _frame_counts_line(results.frame_counts),
        f"- predict: {results.seconds_per_frame:.3f} s per frame (batched, greedy CoT"
        f"{' + occupancy' if results.occupancy is not None else ''}); evaluation took {results.seconds_total:.1f} s",
        f"- meta actions unparsable in the generated text: {results.meta_action.num_unparsed} of "
        f"{results.meta_action.num_frames} (scored as the fallback action)",
        "",
        shift + SECTION_TABLE1,
        "",
        planning_table([ReportRow(method, (planning,))]),
        shift + SECTION_TABLE3,
        "",
        qa_table([ReportRow(method, (results.qa,))]) if results.qa is not None
        else "The split holds no NuScenes-QA questions.\n",
        shift + SECTION_TABLE4,
        "",
        meta_action_table([ReportRow(method, (results.meta_action,),
                                     (("Occupancy", _mark(trained_with_occupancy(trained))),))]),
        meta_action_confusion_table(results.meta_action),
        shift + SECTION_TABLE5,
        "",
        planning_table([ReportRow(method, (planning,),
                                  (("Ego trajectory", _mark(config.planning.use_ego_history)),))]),
        shift + SECTION_OCC,
        "",
    ]
    occ_rows = []
    if results.occupancy is not None:
        occ_rows.append(ReportRow("label grid 200x200x16 (official)", (results.occupancy,)))
    if results.occupancy_model_grid is not None:
        grid = "x".join(str(n) for n in config.grid_xyz)
        occ_rows.append(ReportRow(f"model grid {grid}", (results.occupancy_model_grid,)))
    if occ_rows:
        lines += [
            occupancy_table(occ_rows),
            "Camera mask; one confusion matrix over the split; mIoU over classes 0-16 whose union is "
            "non-empty (a class absent from truth and prediction is skipped, never scored 1). The official "
            "row scores the prediction upsampled (nearest) to the label resolution.",
            "",
        ]
    else:
        lines += ["Occupancy was not decoded in this evaluation.", ""]
    lines += [shift + SECTION_PICTURES, ""]
    for frame in results.pictures:
        for kind, path in frame.items():
            lines += [f"![{PICTURE_CAPTIONS.get(kind, kind)}]({picture_prefix}{path})", ""]
    if not results.pictures:
        lines += ["No frame was pictured.", ""]
    lines += [shift + SECTION_COT, ""]
    for example in results.examples:
        lines += [f"Frame `{example['sample_token']}`, prompt: {example['prompt']}", "",
                  "generated:", "", _quoted(example["text"]), "", "ground truth:", "", _quoted(example["gt_text"]), ""]
    if not results.examples:
        lines += ["No frame was pictured.", ""]
    return "\n".join(lines)


def _frame_counts_line(counts: FrameCounts) -> str:
    """Each metric's frame set, stated beside the numbers (they differ: see evaluate.py)."""
    return (f"- frames scored: NuScenes-QA {counts.qa_questions} questions on {counts.qa_frames} frames; "
            f"Occ3D mIoU {counts.occupancy} frames; planning L2 / collision, ST-P3 / VAD conventions "
            f"{counts.planning} frames (all {FUTURE_STEPS} future waypoints), UniAD convention {counts.planning_uniad} "
            f"frames (every driving frame, missing waypoints masked); meta action {counts.meta_action} frames "
            "(with a future label)")


def _quoted(text: str) -> str:
    """A Markdown block quote that keeps the text's lines (an empty generation shows as such)."""
    return "\n".join(f"> {line}" for line in (text.splitlines() or ["(empty)"]))
