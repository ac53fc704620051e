"""A Rerun recording of closed-loop routes (`occvla drive ... --rerun FILE.rrd`), with the viz layers
(occvla.viz.rerun_layers) and their entity names.

Each route has its own time line, named after the route and counted in seconds of route time (the
viewer's time-line menu picks a route); `step` is a sequence time line over the steps as logged.
Per route, at its start (the route's map):
    world/map/drivable_area        LineStrips3D, the outline the scorers read (sim.drivable_area)
    world/map/lane_lines           LineStrips3D, the main road's lane dividers and centre line
    world/map/structures           Boxes3D, the layout's buildings / trees / hedges (Occ3D class ids)
    world/goal                     Points3D, the end of the route's path
Per 0.5 s step, as the policy saw and planned it:
    world/ego_vehicle              Transform3D, the ego pose (world <- ego)
    world/ego_vehicle/CAM_FRONT    the rendered front camera on its pinhole (the step keeps no other view)
    world/ego_vehicle/trajectory/planned   LineStrips3D, the step's plan (ego frame)
    world/trajectory/driven        LineStrips3D, the ego's trace so far (world frame)
    world/agents                   Boxes3D labelled with their nuScenes categories (world frame)
    text/meta_action, text/chain_of_thought   TextDocument (the model's; the expert's reason; cleared if none)
    metrics/{ego_speed_mps, traffic_speed_mps, route_completion_pct, driving_score}   Scalars, so far
    text/infractions               TextLog, at each infraction's time
    text/route                     TextDocument at the end: how the route ended and its scores
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from occvla.constants import KEYFRAME_DT_S
from occvla.data.frame_types import CameraInfo
from occvla.drive.closed_loop import ROUTE_DEVIATION_M, RouteResult, VideoFrame, station_and_offset
from occvla.drive.driving_score import driving_score, route_completion_pct
from occvla.sim import agents as sim_agents
from occvla.sim.drivable_area import drivable_area
from occvla.sim.rig import make_rig
from occvla.sim.world import GROUND_TOP_Z, LANE_WIDTH_M, Layout
from occvla.viz import rerun_layers as layers
from occvla.viz.rerun_blueprint import recording_blueprint
from occvla.viz.rerun_recording import import_rerun, rerun_recording

STEP_TIMELINE = "step"
MAP = f"{layers.WORLD}/map"
DRIVABLE_AREA = f"{MAP}/drivable_area"
LANE_LINES = f"{MAP}/lane_lines"
STRUCTURES = f"{MAP}/structures"
GOAL = f"{layers.WORLD}/goal"
AGENTS = f"{layers.WORLD}/agents"
DRIVEN = f"{layers.WORLD}/trajectory/driven"
INFRACTIONS = f"{layers.TEXT}/infractions"
ROUTE_TEXT = f"{layers.TEXT}/route"
FRONT_CAMERA = "CAM_FRONT"
MAP_Z_M = GROUND_TOP_Z + 0.02  # the map's lines lie on the road, under the trajectories
AGENT_HEIGHT_M = {c.category: c.size_wlh[2] for c in vars(sim_agents).values() if isinstance(c, sim_agents.AgentClass)}
DEFAULT_AGENT_HEIGHT_M = 1.5
COLORS = {"drivable_area": (200, 200, 200), "lane_lines": (120, 120, 120), "driven": (255, 255, 255),
          "goal": (0, 255, 0)}

RouteRecorder = Callable[[RouteResult, Layout], None]


def front_camera_info(width: int, height: int) -> CameraInfo:
    """The renderer's front camera (sim.rig) as the viz layers take a calibrated camera."""
    camera = next(c for c in make_rig(width, height) if c.name == FRONT_CAMERA)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = camera.rotation_ego_from_cam, camera.translation
    return CameraInfo(FRONT_CAMERA, "", width, height, tuple(map(tuple, camera.intrinsic)), tuple(map(tuple, pose)))


def _strips(rec, path: str, strips_xy: list[np.ndarray], color, z_m: float = MAP_Z_M, radius: float = 0.1) -> None:
    rr = import_rerun()
    rec.log(path, rr.LineStrips3D([np.column_stack([s, np.full(len(s), z_m)]).astype(np.float32) for s in strips_xy],
                                  colors=color, radii=radius))


def lane_lines(layout: Layout) -> list[np.ndarray]:
    """The main road's centre line and lane dividers (x_min .. x_max), global."""
    ys = [0.0, *(-k * LANE_WIDTH_M for k in range(1, layout.n_forward + 1)),
          *(k * LANE_WIDTH_M for k in range(1, layout.n_backward + 1))]
    return [np.array([[layout.x_min, y], [layout.x_max, y]]) for y in ys]


def log_route_map(rec, result: RouteResult, layout: Layout) -> None:
    rr = import_rerun()
    _strips(rec, DRIVABLE_AREA, [np.asarray(drivable_area(layout).exterior.coords)], COLORS["drivable_area"])
    _strips(rec, LANE_LINES, lane_lines(layout), COLORS["lane_lines"], radius=0.05)
    structures = layout.structures
    if structures:
        rec.log(STRUCTURES, rr.Boxes3D(
            centers=[(s.cx, s.cy, (s.z0 + s.z1) / 2) for s in structures],
            sizes=[(s.length_x, s.width_y, s.z1 - s.z0) for s in structures],
            class_ids=[s.cls for s in structures], fill_mode="solid", show_labels=False))  # as the voxels
    else:
        rec.log(STRUCTURES, rr.Clear(recursive=False))
    goal = np.asarray(result.route.path_xy)[-1]
    rec.log(GOAL, rr.Points3D([(goal[0], goal[1], MAP_Z_M)], colors=COLORS["goal"], radii=0.6, labels=["goal"]))


def _to_ego(frame: VideoFrame) -> np.ndarray:
    x, y, yaw = frame.pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(frame.plan_xy, dtype=np.float64) - (x, y)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def step_metrics(result: RouteResult, step: int, progress_m: float) -> dict[str, float | None]:
    """The numbers at the step's start: the speeds, the completion so far and the driving score with
    the infractions before it."""
    rc = route_completion_pct(progress_m, result.route.length_m)
    t_s = step * KEYFRAME_DT_S
    return {"ego_speed_mps": result.ego_speeds[step] if step < len(result.ego_speeds) else None,
            "traffic_speed_mps": result.traffic_speeds[step] if step < len(result.traffic_speeds) else None,
            "route_completion_pct": rc,
            "driving_score": driving_score(rc, [e for e in result.events if e.t_s <= t_s])}


def log_route(rec, result: RouteResult, layout: Layout, first_step: int = 0) -> int:
    """One driven route on its own time line (its VideoFrames: `run_route(..., record_video=True)`);
    returns the `step` sequence's next value."""
    rr = import_rerun()
    timeline = result.route.route_id
    rec.set_time(timeline, duration=0.0)
    rec.set_time(STEP_TIMELINE, sequence=first_step)
    log_route_map(rec, result, layout)
    path = np.asarray(result.route.path_xy)
    progress_m = 0.0
    for k, frame in enumerate(result.video):
        rec.set_time(timeline, duration=frame.t_s)
        rec.set_time(STEP_TIMELINE, sequence=first_step + k)
        layers.log_ego_pose(rec, (frame.pose[0], frame.pose[1], 0.0), layers.yaw_wxyz(frame.pose[2]))
        if frame.front_camera is not None:
            height, width = frame.front_camera.shape[:2]
            layers.log_cameras(rec, [front_camera_info(width, height)], [frame.front_camera])
        layers.log_trajectory(rec, "planned", np.concatenate([np.zeros((1, 2)), _to_ego(frame)]))
        trace = np.asarray(result.trace_xy[: k + 1], dtype=np.float64)
        layers.log_trajectory(rec, "driven", trace, z_m=MAP_Z_M + 0.03, parent=f"{layers.WORLD}/trajectory")
        agents = frame.agents
        layers.log_boxes(rec, AGENTS,
                         [(x, y, GROUND_TOP_Z + AGENT_HEIGHT_M.get(cat, DEFAULT_AGENT_HEIGHT_M) / 2)
                          for x, y, _, _, _, cat in agents],
                         [(length, width, AGENT_HEIGHT_M.get(cat, DEFAULT_AGENT_HEIGHT_M))
                          for _, _, _, length, width, cat in agents],
                         [yaw for _, _, yaw, _, _, _ in agents], [cat for *_, cat in agents])
        layers.log_text(rec, "meta_action", frame.meta_action)
        layers.log_text(rec, "chain_of_thought", frame.text)
        station, offset = station_and_offset(path, np.asarray(frame.pose[:2]))
        if offset <= ROUTE_DEVIATION_M:
            progress_m = max(progress_m, station)
        layers.log_metrics(rec, step_metrics(result, k, progress_m))
    for event in result.events:
        rec.set_time(timeline, duration=event.t_s)
        rec.log(INFRACTIONS, rr.TextLog(f"{event.kind.value}: {event.detail} at {event.ego_speed_mps:.1f} m/s",
                                        level="WARN"))
    rec.set_time(timeline, duration=result.duration_s)
    summary = {"route": result.route.route_id, "scenario": result.route.scenario, "policy": result.policy,
               "end": result.end.value, "detail": result.end_detail, "scores": result.scores()}
    layers.log_text(rec, "route", json.dumps(summary, indent=1))
    scores = summary["scores"]  # at the end: the route's scores as the results JSON has them
    layers.log_metrics(rec, {"route_completion_pct": scores["route_completion_pct"], "driving_score": scores["driving_score"]})
    return first_step + len(result.video)


@contextlib.contextmanager
def route_recording(path: Path, recording_name: str) -> Iterator[RouteRecorder]:
    """A recorder to call with each route as it is driven; the file is complete when the block ends. Its
    default layout leaves the 3D eye to Rerun (the routes' poses are not known yet when the file opens)."""
    blueprint = recording_blueprint([FRONT_CAMERA], ("meta_action", "chain_of_thought", "route"),
                                    text_logs=(INFRACTIONS.removeprefix(f"{layers.TEXT}/"),))
    with rerun_recording(path, recording_name, blueprint) as rec:
        layers.log_static(rec)
        next_step = 0

        def record(result: RouteResult, layout: Layout) -> None:
            nonlocal next_step
            next_step = log_route(rec, result, layout, next_step)

        yield record
