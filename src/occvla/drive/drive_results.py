"""What `occvla drive` writes, as routes finish: one JSON per route (`routes/<route_id>.json`, written
atomically, so a run killed mid-route loses only that route), and a summary (`summary.json`,
`summary.md`: the table row, the per-scenario rows, the failure list) rewritten after every route.
`--resume` reads the finished routes back and skips them; a route file of another policy or route spec
is refused by name rather than mixed into the table."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.atomic_write import write_text_atomic
from occvla.drive.closed_loop import RouteResult
from occvla.drive.routes import Route

ROUTE_FORMAT = "occvla-drive-route-v1"
ROUTES_DIR = "routes"
SUMMARY_JSON, SUMMARY_MD = "summary.json", "summary.md"


class DriveResultsError(ValueError):
    """A results folder that does not belong to this run (another policy, other routes) or is corrupt."""


def route_record(result: RouteResult) -> dict:
    return {
        "format": ROUTE_FORMAT,
        "route": result.route.to_json(),
        "policy": result.policy,
        "end": result.end.value,
        "end_detail": result.end_detail,
        "duration_s": result.duration_s,
        "progress_m": result.progress_m,
        "scores": result.scores(),
        "infractions": [{"kind": e.kind.value, "t_s": e.t_s, "detail": e.detail, "ego_speed_mps": e.ego_speed_mps}
                        for e in result.events],
        "timing": result.timing.to_json(),
        "trace_xy": [[round(x, 3), round(y, 3)] for x, y in result.trace_xy],
    }


def route_path(out: Path, route: Route) -> Path:
    return Path(out) / ROUTES_DIR / f"{route.route_id}.json"


def write_route(out: Path, record: dict, route: Route) -> Path:
    path = route_path(out, route)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(path, json.dumps(record, indent=1))


def finished_record(out: Path, route: Route, policy: str) -> dict | None:
    """The finished route's record, or None when it has not run; a record of another policy or route
    spec is a DriveResultsError naming the file."""
    path = route_path(out, route)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError as exc:
        raise DriveResultsError(f"{path}: not valid JSON ({exc}); delete it to run the route again") from exc
    if not isinstance(record, dict) or record.get("format") != ROUTE_FORMAT:
        raise DriveResultsError(f"{path}: not an occvla drive route record (format {ROUTE_FORMAT})")
    if record.get("policy") != policy:
        raise DriveResultsError(f"{path}: written by policy {record.get('policy')!r}, not {policy!r}: "
                                "one --out folder per policy")
    if record.get("route") != json.loads(json.dumps(route.to_json())):
        raise DriveResultsError(f"{path}: its route spec differs from this run's ({route.route_id}): "
                                "other --world-seed / --route-frames?")
    return record


@dataclass(frozen=True)
class Summary:
    policy: str
    routes: int
    driving_score: float
    driving_score_sd: float
    route_completion_pct: float
    infraction_penalty: float
    success_rate_pct: float
    efficiency_pct: float | None
    comfort_pct: float | None
    neuroncap: float | None
    neuroncap_routes: int
    infractions: dict[str, int]
    render_s_per_step: float
    policy_s_per_step: float
    sim_s_per_step: float
    steps: int  # closed-loop steps driven over the routes (what the per-step timings are averaged over)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return None if not values else float(np.mean(values))


def summarise(policy: str, records: list[dict]) -> Summary:
    scores = [r["scores"] for r in records]
    ds = [s["driving_score"] for s in scores]
    infractions: dict[str, int] = {}
    for r in records:
        for e in r["infractions"]:
            infractions[e["kind"]] = infractions.get(e["kind"], 0) + 1
    steps = sum(r["timing"]["steps"] for r in records)

    def per_step(key: str) -> float:
        return sum(r["timing"][key] * r["timing"]["steps"] for r in records) / max(steps, 1)

    ncap = [s["neuroncap"] for s in scores if s["neuroncap"] is not None]
    return Summary(
        policy=policy, routes=len(records), driving_score=float(np.mean(ds)),
        driving_score_sd=float(np.std(ds, ddof=1)) if len(ds) > 1 else 0.0,
        route_completion_pct=float(np.mean([s["route_completion_pct"] for s in scores])),
        infraction_penalty=float(np.mean([s["infraction_penalty"] if s["infraction_penalty"] is not None else 1.0
                                          for s in scores])),
        success_rate_pct=100.0 * float(np.mean([s["success"] for s in scores])),
        efficiency_pct=_mean(s["efficiency_pct"] for s in scores), comfort_pct=_mean(s["comfort_pct"] for s in scores),
        neuroncap=_mean(ncap), neuroncap_routes=len(ncap), infractions=infractions,
        render_s_per_step=per_step("render_s_per_step"), policy_s_per_step=per_step("policy_s_per_step"),
        sim_s_per_step=per_step("sim_s_per_step"), steps=steps,
    )


TABLE_HEADER = ("| policy | routes | DS | RC (%) | penalty | success (%) | efficiency (%) | comfort (%) | NeuroNCAP "
                "| infractions | render s/step | policy s/step | sim s/step |\n"
                "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: |")


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_row(s: Summary) -> str:
    infractions = ", ".join(f"{k} {v}" for k, v in sorted(s.infractions.items())) or "none"
    ncap = "-" if s.neuroncap is None else f"{s.neuroncap:.2f} ({s.neuroncap_routes})"
    return (f"| {s.policy} | {s.routes} | {s.driving_score:.1f} ± {s.driving_score_sd:.1f} | {s.route_completion_pct:.1f} "
            f"| {s.infraction_penalty:.2f} | {s.success_rate_pct:.0f} | {_f(s.efficiency_pct)} | {_f(s.comfort_pct)} "
            f"| {ncap} | {infractions} | {s.render_s_per_step:.3f} | {s.policy_s_per_step:.3f} | {s.sim_s_per_step:.3f} |")


def failure_lines(records: list[dict]) -> list[str]:
    lines = []
    for r in records:
        if r["end"] != "completed" or r["infractions"]:
            what = "; ".join(f"{e['kind']} at t = {e['t_s']:.1f} s ({e['detail']})" for e in r["infractions"]) or "-"
            lines.append(f"| {r['route']['route_id']} | {r['route']['scenario']} | {r['end']} | {r['end_detail']} | {what} |")
    return lines


def write_summary(out: Path, policy: str, records: list[dict], header: str) -> Summary:
    summary = summarise(policy, records)
    scenarios = sorted({r["route"]["scenario"] for r in records})
    md = [f"# occvla drive: {policy}", "", header, "", TABLE_HEADER, table_row(summary), "", "## By scenario", "",
          TABLE_HEADER]
    for scenario in scenarios:
        part = summarise(f"{policy} / {scenario}", [r for r in records if r["route"]["scenario"] == scenario])
        md.append(table_row(part))
    md += ["", "## Failures (route, why it ended, infractions)", ""]
    fails = failure_lines(records)
    md += (["| route | scenario | end | detail | infractions |", "| --- | --- | --- | --- | --- |", *fails]
           if fails else ["none"])
    write_text_atomic(Path(out) / SUMMARY_MD, "\n".join(md) + "\n")
    write_text_atomic(Path(out) / SUMMARY_JSON, json.dumps({"summary": summary.__dict__, "header": header,
                                                            "routes": [r["route"]["route_id"] for r in records]},
                                                           indent=1))
    return summary
