"""One policy over a list of routes, results written as each route finishes (`drive_results`), a
route already finished skipped on `resume`; what `occvla drive` and the benchmark run."""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from occvla.drive.closed_loop import RouteResult, run_route
from occvla.drive.drive_policies import DrivePolicy, ExpertPolicy, policy_by_name
from occvla.drive.drive_results import (
    ROUTES_DIR,
    DriveResultsError,
    Summary,
    finished_record,
    route_record,
    write_route,
    write_summary,
)
from occvla.drive.drive_video import write_route_gif
from occvla.drive.live_world import RouteStart
from occvla.drive.routes import Route
from occvla.sim.world import Layout

VIDEOS_DIR = "videos"


@dataclass(frozen=True)
class DriveRun:
    routes: list[Route]
    policy: str  # expert | cv | admlp | a checkpoint path
    out: Path
    resume: bool = False
    video: bool = False
    image_wh: tuple[int, int] = (112, 112)
    device: str = "cpu"
    admlp_train_seed: int = 0
    rerun: Path | None = None  # a Rerun recording of the routes driven (drive_rerun)


def policy_factory(spec: str, device: str, admlp_train_seed: int) -> tuple[str, Callable[[RouteStart], DrivePolicy]]:
    """(the policy's row name, route start -> the policy): the expert is the route's own world ego, the
    others are built once (a checkpoint loads once, the AD-MLP is fitted once)."""
    if spec == "expert":
        return "expert", lambda start: ExpertPolicy(start.expert)
    policy = policy_by_name(spec, device, admlp_train_seed)
    return policy.name, lambda start: policy


def run_drive(run: DriveRun, header: str, log: Callable[[str], None] | None = None) -> Summary:
    out = Path(run.out)
    if (out / ROUTES_DIR).is_dir() and any((out / ROUTES_DIR).iterdir()) and not run.resume:
        raise DriveResultsError(f"{out / ROUTES_DIR} holds finished routes: pass --resume to go on, or a new --out")
    name, make_policy = policy_factory(run.policy, run.device, run.admlp_train_seed)
    video_routes = len(run.routes) if run.video else 0
    if run.rerun is None:
        return drive_routes(run.routes, name, make_policy, out, header, run.resume, video_routes, run.image_wh, log)
    from occvla.drive.drive_rerun import route_recording

    with route_recording(run.rerun, f"occvla drive {name} {out.name}") as recorder:
        return drive_routes(run.routes, name, make_policy, out, header, run.resume, video_routes, run.image_wh, log,
                            recorder)


def drive_routes(routes: list[Route], name: str, make_policy: Callable[[RouteStart], DrivePolicy], out: Path,
                 header: str, resume: bool = False, video_routes: int = 0, image_wh: tuple[int, int] = (112, 112),
                 log: Callable[[str], None] | None = None,
                 recorder: Callable[[RouteResult, Layout], None] | None = None) -> Summary:
    """Drive the routes with a built policy (`policy_factory`), results written as each finishes; a GIF
    of each of the first `video_routes` routes in OUT/videos; each route driven passed to `recorder`."""
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    records = []
    for i, route in enumerate(routes):
        done = finished_record(out, route, name) if resume else None
        if done is not None:
            log(f"[{i + 1}/{len(routes)}] {route.route_id}: finished earlier, skipped")
            records.append(done)
            continue
        video = i < video_routes
        result = run_route(route, make_policy, image_wh, record_video=video or recorder is not None)
        record = route_record(result)
        write_route(out, record, route)
        if video or recorder is not None:
            from occvla.drive.live_world import start_route_world  # the layout only (cheap: no render)
            from occvla.drive.routes import SCENE_FRAMES

            layout = start_route_world(route.world_seed, route.scene_index, SCENE_FRAMES).world.layout
            if video:
                write_route_gif(out / VIDEOS_DIR / f"{route.route_id}.gif", result, layout)
            if recorder is not None:
                recorder(result, layout)
        records.append(record)
        s = record["scores"]
        log(f"[{i + 1}/{len(routes)}] {route.route_id} ({route.scenario}): {result.end.value}, "
            f"DS {s['driving_score']:.1f}, RC {s['route_completion_pct']:.1f} %, "
            f"{len(result.events)} infraction(s), {result.duration_s:.1f} s driven")
        write_summary(out, name, records, header)
    return write_summary(out, name, records, header)
