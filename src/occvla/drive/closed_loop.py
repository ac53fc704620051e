"""One route driven closed-loop: every 0.5 s the policy plans from the ego's actual state, the bicycle
model (`metrics.plan_tracking`) drives the first 0.5 s of the plan at 10 Hz, the other agents step
around where the ego now is, the light cycles; infractions are checked at every 10 Hz state, with the
agents between their 0.5 s states interpolated linearly.

The route ends on reaching its goal, at the first collision (the world's agents have no contact
physics: an ego that hit something would drive through it), on leaving the route by more than
ROUTE_DEVIATION_M, at the time limit (a route whose logged drive ends standing completes when the ego
stands at its goal, `routes.STANDING_END_MPS`), or when the policy's plan is unusable (non-finite, not
6 x 2, or the policy raised): that route is scored as a failure with the reason recorded, the run goes on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from shapely import STRtree

from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M, FUTURE_STEPS, KEYFRAME_DT_S
from occvla.drive.drive_policies import DriveObservation, DrivePolicy, PolicyPlan, ego_frame_kinematics
from occvla.drive.driving_score import (
    Infraction,
    InfractionEvent,
    RouteEnd,
    comfort_pct,
    driving_score,
    efficiency_pct,
    is_success,
    neuroncap_score,
    route_completion_pct,
)
from occvla.drive.live_world import (
    LiveWorld,
    Pose,
    RouteStart,
    on_main_road,
    render_cameras,
    start_route_world,
)
from occvla.drive.routes import SCENE_FRAMES, STANDING_END_MPS, Route
from occvla.metrics.pdm_score import box
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates, track_plan
from occvla.sim.agents import PEDESTRIAN, Motion
from occvla.sim.world import GROUND_TOP_Z

SUBSTEPS = round(KEYFRAME_DT_S / TRACK_DT_S)  # tracked states per closed-loop step
ROUTE_DEVIATION_M = 30.0  # farther than this from the route's path: the ego has left the route
GOAL_TOLERANCE_M = 1.0  # within this of the path's end the route is complete
STOP_SPEED_MPS = 0.1  # a stop at a stop sign: slower than this (CARLA's stop test threshold) ...
STOP_ZONE_M = 5.0  # ... with the front bumper within this distance before the line
TRAFFIC_RADIUS_M = 50.0  # the moving traffic the ego's efficiency is compared with
NEAR_M = 20.0  # boxes farther than this from the ego are not tested for contact
EGO_HEIGHT_M = 1.8  # roughly nuScenes' Renault Zoe (1.56 m) with its roof sensors


@dataclass
class StepTiming:
    render_s: float = 0.0
    policy_s: float = 0.0
    sim_s: float = 0.0
    steps: int = 0

    def to_json(self) -> dict:
        per = max(self.steps, 1)
        return {"steps": self.steps, "render_s_per_step": self.render_s / per, "policy_s_per_step": self.policy_s / per,
                "sim_s_per_step": self.sim_s / per}


@dataclass
class VideoFrame:
    """One step as the route's GIF shows it (global frame)."""

    t_s: float
    pose: Pose
    plan_xy: np.ndarray  # the plan's waypoints, global
    agents: list[tuple[float, float, float, float, float, str]]  # x, y, yaw, length, width, category
    front_camera: np.ndarray | None
    meta_action: str | None
    text: str | None


@dataclass
class RouteResult:
    route: Route
    policy: str
    end: RouteEnd
    end_detail: str
    duration_s: float
    progress_m: float
    events: list[InfractionEvent]
    trace_xy: list[tuple[float, float]]  # the ego's 2 Hz positions, global
    ego_speeds: list[float]
    traffic_speeds: list[float | None]
    driven: TrackedStates  # the 10 Hz states the ego drove, global
    timing: StepTiming
    video: list[VideoFrame] = field(default_factory=list)

    @property
    def completion_pct(self) -> float:
        if self.end == RouteEnd.COMPLETED:
            return 100.0
        return route_completion_pct(self.progress_m, self.route.length_m)

    def scores(self) -> dict:
        rc = self.completion_pct
        ds = driving_score(rc, self.events)
        neuroncap = (neuroncap_score(self.events, self.route.start_speed_mps)
                     if self.route.scenario == "stationary obstacle" else None)
        return {"driving_score": ds, "route_completion_pct": rc, "infraction_penalty": ds / rc if rc > 0 else None,
                "success": is_success(rc, self.events), "neuroncap": neuroncap,
                "efficiency_pct": efficiency_pct(self.ego_speeds, self.traffic_speeds),
                "comfort_pct": comfort_pct(self.driven)}


class _Contacts:
    """The boxes an ego can hit: static structures (indexed once per route) and the agents."""

    def __init__(self, world: LiveWorld):
        # a light's mast spans the lane overhead: only what reaches below the car's roof can be hit
        self.structures = [box(s.cx, s.cy, 0.0, s.length_x, s.width_y) for s in world.layout.structures
                           if s.z0 < GROUND_TOP_Z + EGO_HEIGHT_M]
        self.tree = STRtree(self.structures)

    def static_hit(self, ego_box) -> bool:
        return len(self.tree.query(ego_box, predicate="intersects")) > 0


def _collision_kind(category: str) -> Infraction:
    if category == PEDESTRIAN.category:
        return Infraction.COLLISION_PEDESTRIAN
    if category.startswith("vehicle."):
        return Infraction.COLLISION_VEHICLE
    return Infraction.COLLISION_STATIC  # barriers, cones


def station_and_offset(path_P2: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(distance along the polyline of p's nearest point on it, p's distance from it)."""
    seg = np.diff(path_P2, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    rel = p - path_P2[:-1]
    u = np.clip(np.einsum("ij,ij->i", rel, seg) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    foot = path_P2[:-1] + seg * u[:, None]
    dist = np.linalg.norm(foot - p, axis=1)
    best = int(np.argmin(dist))
    return float(cum[best] + u[best] * seg_len[best]), float(dist[best])


def check_plan(plan: PolicyPlan) -> str | None:
    """Why a plan cannot be driven, or None."""
    wp = np.asarray(plan.waypoints_T2)
    if wp.shape != (FUTURE_STEPS, 2):
        return f"plan has shape {wp.shape}, expected ({FUTURE_STEPS}, 2) waypoints"
    if not np.isfinite(wp).all():
        return f"plan has non-finite waypoints {wp.tolist()}"
    return None


def never_reversing(plan_T2: np.ndarray) -> np.ndarray:
    """The plan with each waypoint's forward coordinate held at least at the previous one's (and at
    0): the world's cars never reverse, and the tracker measures a plan by its path length, so a
    stand-still plan a few centimetres behind the ego would otherwise be driven as a forward creep."""
    out = np.array(plan_T2, dtype=np.float64)
    out[:, 0] = np.maximum.accumulate(np.maximum(out[:, 0], 0.0))
    return out


def _to_global(pose: Pose, xy_T2: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([pose[0] + c * xy_T2[:, 0] - s * xy_T2[:, 1], pose[1] + s * xy_T2[:, 0] + c * xy_T2[:, 1]], axis=1)


def _traffic_speed(world: LiveWorld, pose: Pose) -> float | None:
    speeds = [a.v for a in world.agents if a.motion == Motion.LANE and a.axis == 0 and a.direction > 0
              and a.cls.category.startswith("vehicle.") and a.cls.category != "vehicle.bicycle"
              and math.hypot(a.x - pose[0], a.y - pose[1]) < TRAFFIC_RADIUS_M and a.v > 0.5]
    return float(np.mean(speeds)) if speeds else None


class _LineChecks:
    """Red light and stop sign: the front bumper crossing the forward lanes' stop line."""

    def __init__(self, world: LiveWorld):
        lay, c = world.layout, world.controls
        self.line_x = None if lay.intersection_x is None else lay.intersection_entry_x()
        self.light, self.stop = c.light, c.stop_sign
        self.stopped_at_sign = False
        self.right_y = lay.road_right_y

    def check(self, front_before: np.ndarray, front_after: np.ndarray, yaw: float, speed: float,
              t_s: float, clock_s: float) -> InfractionEvent | None:
        """`t_s`: route time (what the event records); `clock_s`: the world's clock, the light's."""
        if self.line_x is None:
            return None
        x = self.line_x
        in_approach = self.right_y <= front_after[1] <= 0.0 and math.cos(yaw) > 0.5
        if self.stop is not None and in_approach and x - STOP_ZONE_M <= front_after[0] <= x and speed < STOP_SPEED_MPS:
            self.stopped_at_sign = True
        if not (front_before[0] < x <= front_after[0] and in_approach):
            return None
        if self.light is not None and self.light.state(clock_s).must_stop:
            return InfractionEvent(Infraction.RED_LIGHT, t_s, f"crossed the stop line on {self.light.state(clock_s).value}",
                                   speed)
        if self.stop is not None and not self.stopped_at_sign:
            return InfractionEvent(Infraction.STOP_SIGN, t_s, "crossed the stop line without stopping", speed)
        return None


def run_route(route: Route, make_policy: Callable[[RouteStart], DrivePolicy], image_wh: tuple[int, int] = (112, 112),
              record_video: bool = False, progress: Callable[[str], None] | None = None) -> RouteResult:
    timing = StepTiming()
    t0 = time.perf_counter()
    start = start_route_world(route.world_seed, route.scene_index, SCENE_FRAMES)
    world = start.world
    policy = make_policy(start)
    timing.sim_s += time.perf_counter() - t0
    history = list(start.history)
    pose, v = world.ego_poses[0], world.ego_speeds[0]
    path = np.array(route.path_xy)
    contacts, lines = _Contacts(world), _LineChecks(world)
    events: list[InfractionEvent] = []
    progress_m = 0.0
    fine: dict[str, list] = {k: [] for k in ("t", "xy", "yaw", "v", "a_lon", "a_lat")}
    ego_speeds, traffic = [], []
    video: list[VideoFrame] = []
    end, detail = RouteEnd.TIMEOUT, f"not at the goal after {route.time_limit_s:.1f} s"
    steps = int(math.ceil(route.time_limit_s / KEYFRAME_DT_S))
    for step in range(steps):
        t_s = step * KEYFRAME_DT_S
        clock_s = world.t_s  # the light's clock (the route starts after the scene's burn-in)
        t_render = time.perf_counter()
        world.regulate()
        images = render_cameras(world, image_wh) if policy.needs_images or record_video else None
        t_policy = time.perf_counter()
        timing.render_s += t_policy - t_render
        hist, vel, acc = ego_frame_kinematics(history)
        obs = DriveObservation(t_s, pose, v, hist, vel, acc, images if policy.needs_images else None, world)
        try:
            plan = policy.plan(obs)
            problem = check_plan(plan)
        except Exception as exc:  # a policy's own error is the route's failure, not the run's
            plan, problem = None, f"the policy raised {type(exc).__name__}: {exc}"
        t_sim = time.perf_counter()
        timing.policy_s += t_sim - t_policy
        timing.steps += 1
        if problem is not None:
            end, detail = RouteEnd.POLICY_FAILURE, f"t = {t_s:.1f} s: {problem}"
            break
        states = track_plan(never_reversing(np.asarray(plan.waypoints_T2, dtype=np.float64)), v)
        seg_xy = _to_global(pose, states.xy_T2[: SUBSTEPS + 1])
        seg_yaw = pose[2] + states.yaw_T[: SUBSTEPS + 1]
        if record_video:
            video.append(VideoFrame(t_s, pose, _to_global(pose, np.asarray(plan.waypoints_T2)),
                                    [(a.x, a.y, a.yaw, a.length, a.cls.size_wlh[0], a.cls.category) for a in world.agents],
                                    None if images is None else images[0], plan.meta_action, plan.text))
        world.step_agents(pose, v, on_main_road(world.layout, pose))
        ego_speeds.append(v)
        traffic.append(_traffic_speed(world, pose))
        for k in range(SUBSTEPS):
            fine["t"].append(t_s + k * TRACK_DT_S)
            fine["xy"].append(seg_xy[k])
            fine["yaw"].append(seg_yaw[k])
            fine["v"].append(states.speed_T[k])
            fine["a_lon"].append(states.accel_lon_T[k])
            fine["a_lat"].append(states.accel_lat_T[k])
        hit = _first_contact(world, contacts, seg_xy, seg_yaw, states.speed_T, t_s)
        for k in range(1, SUBSTEPS + 1):
            fb = seg_xy[k - 1] + EGO_LENGTH_M / 2 * np.array([math.cos(seg_yaw[k - 1]), math.sin(seg_yaw[k - 1])])
            fa = seg_xy[k] + EGO_LENGTH_M / 2 * np.array([math.cos(seg_yaw[k]), math.sin(seg_yaw[k])])
            line = lines.check(fb, fa, float(seg_yaw[k]), float(states.speed_T[k]), t_s + k * TRACK_DT_S,
                               clock_s + k * TRACK_DT_S)
            if line is not None and (hit is None or line.t_s <= hit.t_s):
                events.append(line)
        pose, v = (float(seg_xy[-1, 0]), float(seg_xy[-1, 1]), float(seg_yaw[-1])), float(states.speed_T[SUBSTEPS])
        world.record_ego(pose, v)
        history.append(pose)
        station, offset = station_and_offset(path, np.array(pose[:2]))
        if offset <= ROUTE_DEVIATION_M:
            progress_m = max(progress_m, station)
        timing.sim_s += time.perf_counter() - t_sim
        if progress is not None:
            progress(f"{route.route_id} t={t_s + KEYFRAME_DT_S:5.1f}s v={v:4.1f} m/s progress {progress_m:5.1f}"
                     f"/{route.length_m:.1f} m")
        if hit is not None:
            events.append(hit)
            end, detail = RouteEnd.COLLISION, f"t = {hit.t_s:.1f} s: {hit.detail} at {hit.ego_speed_mps:.1f} m/s"
            break
        if offset > ROUTE_DEVIATION_M:
            end, detail = RouteEnd.ROUTE_DEVIATION, f"t = {t_s:.1f} s: {offset:.1f} m from the route"
            break
        if progress_m >= route.length_m - GOAL_TOLERANCE_M and (not route.ends_standing or v < STANDING_END_MPS):
            end, detail = RouteEnd.COMPLETED, f"goal reached at t = {t_s + KEYFRAME_DT_S:.1f} s"
            break
    fine["t"].append(len(ego_speeds) * KEYFRAME_DT_S)
    fine["xy"].append(np.array(pose[:2]))
    fine["yaw"].append(pose[2])
    fine["v"].append(v)
    fine["a_lon"].append(fine["a_lon"][-1] if fine["a_lon"] else 0.0)
    fine["a_lat"].append(fine["a_lat"][-1] if fine["a_lat"] else 0.0)
    driven = TrackedStates(np.array(fine["t"]), np.array(fine["xy"]).reshape(-1, 2), np.array(fine["yaw"]),
                           np.array(fine["v"]), np.array(fine["a_lon"]), np.array(fine["a_lat"]))
    return RouteResult(route, policy.name, end, detail, len(ego_speeds) * KEYFRAME_DT_S, progress_m, events,
                       [tuple(p[:2]) for p in world.ego_poses], ego_speeds, traffic, driven, timing, video)


def _first_contact(world: LiveWorld, contacts: _Contacts, seg_xy: np.ndarray, seg_yaw: np.ndarray,
                   speed_T: np.ndarray, t_s: float) -> InfractionEvent | None:
    """The first contact of the ego over one step's 10 Hz states (agents interpolated between their
    states at the step's start and end), or None."""
    near = []
    for a in world.agents:
        (x0, y0, yaw0, _), (x1, y1, yaw1, _) = a.history[-2], a.history[-1]
        if math.hypot(x0 - seg_xy[0, 0], y0 - seg_xy[0, 1]) < NEAR_M + a.length:
            near.append((a, x0, y0, yaw0, x1, y1, yaw1))
    for k in range(1, SUBSTEPS + 1):
        ego = box(float(seg_xy[k, 0]), float(seg_xy[k, 1]), float(seg_yaw[k]), EGO_LENGTH_M, EGO_WIDTH_M)
        u = k / SUBSTEPS
        for a, x0, y0, yaw0, x1, y1, yaw1 in near:
            other = box(x0 + u * (x1 - x0), y0 + u * (y1 - y0), yaw0 + u * (yaw1 - yaw0), a.length, a.cls.size_wlh[0])
            if ego.intersects(other):
                kind = _collision_kind(a.cls.category)
                return InfractionEvent(kind, t_s + k * TRACK_DT_S, f"hit a {a.cls.category} ({a.motion.value})",
                                       float(speed_T[k]))
        if contacts.static_hit(ego):
            return InfractionEvent(Infraction.COLLISION_STATIC, t_s + k * TRACK_DT_S, "hit a structure (layout)",
                                   float(speed_T[k]))
    return None
