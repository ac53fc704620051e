"""Markdown tables shaped like the paper's, rendered from the metric result dataclasses.

Every table takes rows of `ReportRow`: a method name, optional setting columns (e.g.
("Occupancy", "✓") for the paper's Table 4, ("Ego trajectory", "✗") for Table 5), and one result
per seed. One result prints the value; several print "mean ± sd" (sample standard deviation over
seeds), so an ablation's spread is part of the table. A value no seed has (no frame, no question
of that group) prints `MISSING`.

  planning_table        Table 1: L2 1s/2s/3s/Avg in both conventions, with collision rates
  qa_table              Table 3: NuScenes-QA per type h0/h1/all and overall accuracy
  meta_action_table     Table 4: speed / trajectory (direction) / Avg. / Overall, percent
  occupancy_table       Occ3D mIoU, geometric IoU and per-class IoU
  meta_action_confusion_table   the confusion matrices behind Table 4 (one result)
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from occvla.constants import OCC_CLASS_NAMES, OCC_MIOU_CLASSES
from occvla.core.meta_action import DirectionAction, VelocityAction
from occvla.metrics import (
    CONVENTION_FRAME_SETS,
    HORIZON_NAMES,
    QA_TEMPLATE_TYPES,
    CollisionResult,
    HorizonValues,
    MetaActionResult,
    OccupancyResult,
    PlanningFrameSet,
    PlanningL2Result,
    QAResult,
)

MISSING = "-"
L2_DECIMALS = 2  # metres, as the paper's Tables 1, 2 and 5
COLLISION_DECIMALS = 2  # percent
META_ACTION_DECIMALS = 2  # percent, as the paper's Table 4
QA_DECIMALS = 1  # percent, as the paper's Table 3
OCC_DECIMALS = 2  # percent

# The planning conventions, spelled out wherever a number is printed (see metrics/planning.py).
STP3_CONVENTION = "ST-P3: mean over waypoints up to T"
UNIAD_CONVENTION = "UniAD: at waypoint T"
ANY_COLLISION_CONVENTION = "any collision up to T"
PLANNING_LEGEND = (
    "L2 in metres, collision in percent; 1s/2s/3s = waypoints 2/4/6 at 2 Hz, Avg. = mean of the three. "
    f"'{STP3_CONVENTION}' averages per-waypoint values over waypoints 1..T (ST-P3/VAD); "
    f"'{UNIAD_CONVENTION}' takes the value at T (UniAD); "
    f"'{ANY_COLLISION_CONVENTION}' counts a frame once if it collides at any step up to T."
)
# Each row's name in metrics.json's `planning_frame_sets`, whose frame set it scores (metrics/planning.py).
_CONVENTION_KEYS = {STP3_CONVENTION: "st_p3", UNIAD_CONVENTION: "uniad", ANY_COLLISION_CONVENTION: "any_collision"}


@dataclass(frozen=True)
class PlanningEntry:
    """What the planning table needs from one run: L2 and, when agent boxes were available, collision."""

    l2: PlanningL2Result
    collision: CollisionResult | None = None


@dataclass(frozen=True)
class ReportRow:
    """One table row: `results` holds one result dataclass per seed (at least one)."""

    method: str
    results: tuple[Any, ...]
    settings: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if not self.results:
            raise ValueError(f"ReportRow {self.method!r}: results must hold at least one result")
        if not isinstance(self.results, tuple):
            raise ValueError(
                f"ReportRow {self.method!r}: results must be a tuple, got {type(self.results).__name__}"
            )


def format_values(values: Sequence[float | None], decimals: int) -> str:
    """One value -> "0.28"; several -> "0.28 ± 0.02" over those present; none present -> MISSING."""
    present = [v for v in values if v is not None]
    if not present:
        return MISSING
    mean = statistics.fmean(present)
    if len(present) == 1:
        return f"{mean:.{decimals}f}"
    return f"{mean:.{decimals}f} ± {statistics.stdev(present):.{decimals}f}"


def _markdown(header: Sequence[str], numeric_from: int, body: Sequence[Sequence[str]]) -> str:
    """A pipe table; columns from `numeric_from` on are right-aligned (numbers)."""
    align = ["---" if i < numeric_from else "---:" for i in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def _setting_names(rows: Sequence[ReportRow]) -> tuple[str, ...]:
    if not rows:
        raise ValueError("a table needs at least one row")
    names = tuple(name for name, _ in rows[0].settings)
    for row in rows:
        if tuple(name for name, _ in row.settings) != names:
            raise ValueError(
                f"row {row.method!r} has setting columns {row.settings}, the first row has {names}"
            )
    return names


def _cells(row: ReportRow, getters: Sequence[Callable[[Any], float | None]], decimals: int) -> list[str]:
    return [format_values([get(r) for r in row.results], decimals) for get in getters]


def _horizon_getters(pick: Callable[[Any], HorizonValues | None]) -> list[Callable[[Any], float | None]]:
    def getter(i: int) -> Callable[[Any], float | None]:
        def get(result: Any) -> float | None:
            values = pick(result)
            return None if values is None else values.as_tuple()[i]

        return get

    return [getter(i) for i in range(len(HORIZON_NAMES) + 1)]  # 1s, 2s, 3s, avg


def planning_table(rows: Sequence[ReportRow]) -> str:
    """Table 1 shape; each method gets a row per convention. Results: `PlanningEntry`."""
    settings = _setting_names(rows)
    horizons = [*HORIZON_NAMES, "Avg."]
    header = ["Method", *settings, "Convention"]
    header += [f"L2 {h} (m)" for h in horizons] + [f"Col. {h} (%)" for h in horizons]
    conventions = (
        (STP3_CONVENTION, lambda e: e.l2.l2_mean_upto_horizon_m, "rate_mean_of_steps_upto_horizon_pct"),
        (UNIAD_CONVENTION, lambda e: e.l2.l2_at_horizon_m, "rate_at_horizon_pct"),
    )
    body = []
    for row in rows:
        lead = [row.method, *(value for _, value in row.settings)]
        has_collision = any(e.collision is not None for e in row.results)
        for name, pick_l2, collision_field in conventions:

            def pick_collision(e, field=collision_field):
                return None if e.collision is None else getattr(e.collision, field)

            body.append(
                lead
                + [name]
                + _cells(row, _horizon_getters(pick_l2), L2_DECIMALS)
                + _cells(row, _horizon_getters(pick_collision), COLLISION_DECIMALS)
            )
        if has_collision:
            any_getters = _horizon_getters(
                lambda e: None if e.collision is None else e.collision.rate_any_upto_horizon_pct
            )
            body.append(
                lead
                + [ANY_COLLISION_CONVENTION]
                + [MISSING] * len(horizons)
                + _cells(row, any_getters, COLLISION_DECIMALS)
            )
    return (_markdown(header, len(settings) + 2, body) + "\n" + PLANNING_LEGEND + "\n" + _frame_set_caption(rows)
            + _collision_caption(rows))


def _frame_set_caption(rows: Sequence[ReportRow]) -> str:
    """One line per distinct frame count: each convention's frame set and its size (per seed, when
    the seeds differ), prefixed by the row's name when the table's rows differ."""
    lines: dict[str, list[str]] = {}
    for row in rows:
        parts = []
        for convention, key in _CONVENTION_KEYS.items():
            if convention == ANY_COLLISION_CONVENTION and not any(e.collision for e in row.results):
                continue
            frame_set = CONVENTION_FRAME_SETS[key]
            counts = " / ".join(dict.fromkeys(str(e.l2.frames_in(frame_set)) for e in row.results))
            old = frame_set is PlanningFrameSet.EVERY_FRAME and any(e.l2.num_frames_uniad is None for e in row.results)
            where = (f"{PlanningFrameSet.FULL_FUTURE.description} (an evaluation written before UniAD's frame set "
                     "was scored)") if old else frame_set.description
            parts.append(f"'{convention}' {counts} frames, {where}")
        label = " ".join([row.method, *(value for _, value in row.settings)])
        lines.setdefault("; ".join(parts), []).append(label)
    if len(lines) == 1:
        return f"Frames scored: {next(iter(lines))}.\n"
    return "".join(f"Frames scored, {', '.join(labels)}: {text}.\n" for text, labels in lines.items())


def _collision_caption(rows: Sequence[ReportRow]) -> str:
    """The check behind the collision columns, one line per convention present (none: no line)."""
    conventions = dict.fromkeys(e.collision.convention for row in rows for e in row.results if e.collision)
    return "".join(f"Collision check, {c.caption}.\n" for c in conventions)


def qa_table(rows: Sequence[ReportRow]) -> str:
    """Table 3 shape: per template type h0 / h1 / all, then overall accuracy. Results: `QAResult`."""
    settings = _setting_names(rows)
    header = ["Model", *settings]
    getters: list[Callable[[QAResult], float | None]] = []
    for ttype in QA_TEMPLATE_TYPES:
        for part in ("h0", "h1", "all"):
            header.append(f"{ttype} {part} (%)")
            getters.append(lambda r, t=ttype, p=part: getattr(r.by_type[t], f"{p}_pct"))
    header.append("acc (%)")
    getters.append(lambda r: r.accuracy_pct)
    body = [[row.method, *(v for _, v in row.settings), *_cells(row, getters, QA_DECIMALS)] for row in rows]
    return _markdown(header, len(settings) + 1, body)


def meta_action_table(rows: Sequence[ReportRow]) -> str:
    """Table 4 shape: speed, trajectory (direction), their Avg., Overall (both right). Results: `MetaActionResult`."""
    settings = _setting_names(rows)
    header = ["Method", *settings, "speed (%)", "trajectory (%)", "Avg. (%)", "Overall (%)"]
    getters: list[Callable[[MetaActionResult], float | None]] = [
        lambda r: r.velocity_accuracy_pct,
        lambda r: r.direction_accuracy_pct,
        lambda r: r.average_pct,
        lambda r: r.overall_pct,
    ]
    body = [
        [row.method, *(v for _, v in row.settings), *_cells(row, getters, META_ACTION_DECIMALS)]
        for row in rows
    ]
    return _markdown(header, len(settings) + 1, body)


def occupancy_table(rows: Sequence[ReportRow]) -> str:
    """Occ3D table: mIoU (classes 0-16, absent classes skipped), geometric IoU, per-class IoU."""
    settings = _setting_names(rows)
    header = ["Method", *settings, "mIoU (%)", "IoU geo (%)", *(OCC_CLASS_NAMES[c] for c in OCC_MIOU_CLASSES)]
    getters: list[Callable[[OccupancyResult], float | None]] = [
        lambda r: r.miou_pct,
        lambda r: r.geometric_iou_pct,
    ]
    getters += [lambda r, c=c: r.iou_pct_by_class[c] for c in OCC_MIOU_CLASSES]
    body = [[row.method, *(v for _, v in row.settings), *_cells(row, getters, OCC_DECIMALS)] for row in rows]
    return _markdown(header, len(settings) + 1, body)


def meta_action_confusion_table(result: MetaActionResult) -> str:
    """Velocity and direction confusion matrices (rows = ground truth, columns = prediction), counts."""
    parts = []
    for title, names, matrix in (
        ("velocity", [v.text for v in VelocityAction], result.velocity_confusion),
        ("direction", [d.text for d in DirectionAction], result.direction_confusion),
    ):
        header = [f"{title}: truth \\ predicted", *names]
        body = [[name, *(str(v) for v in counts)] for name, counts in zip(names, matrix, strict=True)]
        parts.append(_markdown(header, 1, body))
    return "\n".join(parts)
