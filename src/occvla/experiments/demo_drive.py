"""The demo's closed-loop phase (issue 25 item 6): a handful of short held-out routes of the causal
world, driven by the expert, constant velocity, the AD-MLP and the demo's stage-3 model (`occvla.drive`),
each a row of the report's table; a GIF of the model's first route.

    RUN/drive/<policy>/routes/*.json, summary.{json,md}   as `occvla drive` writes them
    RUN/drive/occvla/videos/<route>.gif                    the model's first route

The AD-MLP is the demo's own: fitted on the demo's train split (what the report's open-loop AD-MLP
row is fitted on), not on a fresh world. Routes are cut at `max_steps` closed-loop steps (their time
limit), so a model that stands or dawdles cannot overrun the demo's budget: such a route times out
with the completion it had.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from occvla.constants import KEYFRAME_DT_S
from occvla.data.records import read_index, read_record
from occvla.drive.drive_policies import AdMlpPolicy, ConstantVelocityPolicy, ExpertPolicy, OccVLADrivePolicy
from occvla.drive.drive_results import TABLE_HEADER, Summary, table_row
from occvla.drive.drive_run import VIDEOS_DIR, drive_routes
from occvla.drive.routes import Route, draw_routes
from occvla.eval.ego_status_planner import train_ego_status_planner
from occvla.experiments.demo_config import DemoDriveSettings

DRIVE_DIR = "drive"
MODEL_FOLDER = "occvla"


@dataclass
class DemoDrive:
    header: str
    routes: list[Route]
    summaries: list[Summary] = field(default_factory=list)
    gif: Path | None = None  # the model's first route


def demo_routes(settings: DemoDriveSettings) -> list[Route]:
    routes = draw_routes(settings.world_seed, settings.routes, settings.route_frames)
    limit_s = settings.max_steps * KEYFRAME_DT_S
    return [dataclasses.replace(r, time_limit_s=min(r.time_limit_s, limit_s)) for r in routes]


def drive_demo(settings: DemoDriveSettings, checkpoint: Path, prepared_train: Path, image_size: int,
               out: Path, log=None) -> DemoDrive:
    routes = demo_routes(settings)
    header = (f"World seed {settings.world_seed} (causal world, held out), {len(routes)} routes of "
              f"{settings.route_frames} logged steps, at most {settings.max_steps} closed-loop steps (0.5 s) each; "
              f"scenarios: {', '.join(r.scenario for r in routes)}.")
    train = [read_record(prepared_train, e.sample_token) for e in read_index(prepared_train).entries]
    admlp = AdMlpPolicy(train_ego_status_planner(train), train_seed=-1)
    model = OccVLADrivePolicy.load(checkpoint)
    policies = (("expert", "expert", lambda start: ExpertPolicy(start.expert)),
                ("cv", "cv", lambda start: ConstantVelocityPolicy()),
                ("admlp", "admlp", lambda start: admlp),
                (MODEL_FOLDER, model.name, lambda start: model))
    result = DemoDrive(header, routes)
    for folder, name, make in policies:
        video_routes = 1 if folder == MODEL_FOLDER else 0
        result.summaries.append(drive_routes(routes, name, make, out / folder, header, video_routes=video_routes,
                                             image_wh=(image_size, image_size), log=log))
    gif = out / MODEL_FOLDER / VIDEOS_DIR / f"{routes[0].route_id}.gif"
    result.gif = gif if gif.is_file() else None
    return result


def drive_line(result: DemoDrive) -> str:
    return "; ".join(f"{s.policy} DS {s.driving_score:.1f}" for s in result.summaries)


def render_drive_section(result: DemoDrive, gif_shown: str | None) -> list[str]:
    lines = ["## Closed-loop driving", "",
             result.header + " Every 0.5 s the policy plans from the ego's actual pose (the model sees the six "
             "cameras rendered there), the bicycle model drives the plan at 10 Hz, the other agents react. DS: "
             "driving score = route completion x infraction penalties (Bench2Drive); a handful of short routes, "
             "so read it as a smoke test of the loop, not a benchmark (benchmarks/drive_closed_loop.py is that).", "",
             TABLE_HEADER, *map(table_row, result.summaries), ""]
    if gif_shown is not None:
        lines += [f"The model's first route ({result.routes[0].route_id}, {result.routes[0].scenario}): "
                  f"![closed loop]({gif_shown})", ""]
    return lines
