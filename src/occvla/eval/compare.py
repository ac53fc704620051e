"""Several evaluations side by side (the paper's ablations, Tables 4 and 5): each compared run is a
method name, its setting columns (e.g. ("Occupancy", "✗"), ("Ego trajectory", "✓")) and one
`occvla eval` output folder per seed; the tables print "mean ± sd" over seeds.

    from occvla.eval.compare import ComparedRun, comparison_report
    comparison_report([
        ComparedRun("OccVLA", (("Occupancy", "✓"),), (Path("runs/s0/eval"), Path("runs/s1/eval"))),
        ComparedRun("OccVLA", (("Occupancy", "✗"),), (Path("runs/nolambda_s0/eval"), Path("runs/nolambda_s1/eval"))),
    ], "Ablation: occupancy supervision")

The results are read back from each folder's metrics.json into the metric result dataclasses, so
the numbers are the evaluation's own, not recomputed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from occvla.data.errors import DataFormatError
from occvla.eval.report_tables import (
    PlanningEntry,
    ReportRow,
    meta_action_table,
    occupancy_table,
    planning_table,
    qa_table,
)
from occvla.eval.results import METRICS_FILE
from occvla.metrics import (
    CollisionConvention,
    CollisionResult,
    HorizonValues,
    MetaActionResult,
    OccupancyResult,
    PlanningL2Result,
    QAResult,
)
from occvla.metrics.qa import QAGroupAccuracy


@dataclass(frozen=True)
class ComparedRun:
    method: str
    settings: tuple[tuple[str, str], ...]
    eval_dirs: tuple[Path, ...]  # one `occvla eval` output folder per seed

    def __post_init__(self) -> None:
        if not self.eval_dirs:
            raise ValueError(f"ComparedRun {self.method!r}: eval_dirs must name at least one evaluation folder")


@dataclass(frozen=True)
class LoadedResults:
    planning: PlanningEntry
    meta_action: MetaActionResult
    occupancy: OccupancyResult | None
    qa: QAResult | None


def _horizons(value: dict | None) -> HorizonValues | None:
    return None if value is None else HorizonValues(**value)


def _tuples(value):
    """JSON lists back to the nested tuples the result dataclasses hold."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def load_results(eval_dir: Path) -> LoadedResults:
    path = Path(eval_dir) / METRICS_FILE
    try:
        results = json.loads(path.read_text())["results"]
    except FileNotFoundError as exc:
        raise DataFormatError(f"{path}: missing (not a finished `occvla eval` folder)") from exc
    except (json.JSONDecodeError, KeyError) as exc:
        raise DataFormatError(f"{path}: not an `occvla eval` metrics file ({exc})") from exc
    try:
        l2, col = results["planning_l2"], results["collision"]
        planning = PlanningEntry(
            l2=PlanningL2Result(_horizons(l2["l2_mean_upto_horizon_m"]), _horizons(l2["l2_at_horizon_m"]),
                                _tuples(l2["l2_per_waypoint_m"]), l2["num_frames"], l2["num_frames_skipped"],
                                # Absent in evaluations from before UniAD's frame set: None says so.
                                _tuples(l2.get("l2_per_waypoint_uniad_m")), l2.get("num_frames_uniad")),
            collision=CollisionResult(
                _horizons(col["rate_mean_of_steps_upto_horizon_pct"]), _horizons(col["rate_at_horizon_pct"]),
                _horizons(col["rate_any_upto_horizon_pct"]), _tuples(col["rate_per_waypoint_pct"]),
                col["num_frames"], col["num_gt_colliding_steps"],
                # Evaluations from before the conventions were named used the exact check.
                CollisionConvention(col.get("convention", CollisionConvention.EXACT.value)),
                _tuples(col.get("rate_per_waypoint_uniad_pct")), col.get("num_frames_uniad")),
        )
        meta = MetaActionResult(**{k: _tuples(v) for k, v in results["meta_action"].items()})
        occ = results["occupancy"]
        occupancy = None if occ is None else OccupancyResult(**{k: _tuples(v) for k, v in occ.items()})
        qa_raw = results["qa"]
        qa = None if qa_raw is None else QAResult(
            accuracy_pct=qa_raw["accuracy_pct"],
            by_type={t: QAGroupAccuracy(**g) for t, g in qa_raw["by_type"].items()},
            num_questions=qa_raw["num_questions"],
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFormatError(f"{path}: result field missing or malformed ({exc})") from exc
    return LoadedResults(planning, meta, occupancy, qa)


def comparison_report(runs: list[ComparedRun], title: str) -> str:
    """Markdown: planning (Tables 1/5 shape), meta action (Table 4), QA (Table 3), occupancy, one row per run."""
    loaded = [[load_results(d) for d in run.eval_dirs] for run in runs]

    def rows(pick, keep=lambda results: True):
        out = []
        for run, results in zip(runs, loaded, strict=True):
            picked = tuple(pick(r) for r in results if keep(r))
            if picked:
                out.append(ReportRow(run.method, picked, run.settings))
        return out

    seeds = ", ".join(f"{run.method} {' '.join(v for _, v in run.settings)}: {len(run.eval_dirs)}" for run in runs)
    parts = [f"# {title}", "", f"Evaluations per row (seeds): {seeds}. Several seeds print mean ± sd.", "",
             "## Planning (Tables 1 / 5)", "", planning_table(rows(lambda r: r.planning)),
             "## Meta-action accuracy (Table 4)", "", meta_action_table(rows(lambda r: r.meta_action))]
    qa_rows = rows(lambda r: r.qa, keep=lambda r: r.qa is not None)
    if qa_rows:
        parts += ["## NuScenes-QA (Table 3)", "", qa_table(qa_rows)]
    occ_rows = rows(lambda r: r.occupancy, keep=lambda r: r.occupancy is not None)
    if occ_rows:
        parts += ["## Occupancy (Occ3D mIoU, label resolution)", "", occupancy_table(occ_rows)]
    return "\n".join(parts)
