"""A nuScenes key frame's scoring scene (`metrics.pdm_score.ScoringScene`) from the records of a nuScenes
dataroot, real or synthetic: what NAVSIM's non-reactive score needs, read through the devkit.

- Agents: the key frame's annotations within `AGENT_RANGE_M`, each with its logged future: its
  annotations in the next key frames (the instance's `next` chain), interpolated in time to the
  scorer's 10 Hz over the 3 s horizon; past its last annotation (it left the annotated range) it goes
  on at its last velocity. Static categories (barriers, cones, debris, bicycle racks) are NAVSIM's
  non-agents: a collision with them scores 1/2.
- The drivable area and the lanes (with their driving direction: their centre lines, discretised
  from `arcline_path_3`) come from the map expansion, read by the devkit's `NuScenesMap` around the
  ego. The synthetic world writes a map it reads (`occvla.sim.hd_map`). A lane's width is its
  polygon's area over its centre line's length (the map has no width field). The intersection, where
  DDC and LK do not apply, is the map's `road_segment` records flagged `is_intersection`; the
  synthetic map writes no road segments, so its scenes have none and score DDC and LK inside the
  junction too (the truth builder, `logged_scene`, exempts it).
- The route is the ego's logged path from this key frame to the scene's end, continued straight.
- No traffic-light state: nuScenes has none (the map's lights have no state), so the scene carries no
  red lights and TLC is 1. No posted limit either (the expert drives at its unposted default).

Everything is in the key frame's ego frame, in the plane (x forward, y left; the ego pose's yaw).
The scorer centres the ego's box on the ego pose, as the synthetic world writes it; nuScenes' ego
pose is the rear axle, so on real data the box sits about 1.3 m behind the car's footprint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapely import affinity, box, unary_union
from shapely.geometry.base import BaseGeometry

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.core.geometry import quaternion_to_matrix, yaw_of_matrix
from occvla.data import nuscenes_source as nus
from occvla.data.devkit import NuScenes, NuScenesMap
from occvla.data.errors import DataFormatError
from occvla.data.lane_map import MAP_EXPANSION_DIR
from occvla.data.safe_names import check_name
from occvla.data.trajectory import US_PER_S, check_pose_finite
from occvla.drive.logged_scene import AGENT_RANGE_M, HISTORY_KEYFRAMES, ROUTE_EXTENSION_M
from occvla.metrics.pdm_lanes import ScoredLane
from occvla.metrics.pdm_score import ScoredAgent, ScoringScene
from occvla.metrics.plan_tracking import TRACK_DT_S, TrackedStates

# nuScenes' categories of NAVSIM's non-agent objects (its barrier, traffic cone, generic object)
STATIC_CATEGORY_PREFIXES = ("movable_object.", "static_object.")
MAP_PATCH_HALF_M = 150.0  # the map read around the ego: the route's 3 s and any agent in range
CENTRELINE_RESOLUTION_M = 0.5
HORIZON_S = FUTURE_STEPS * KEYFRAME_DT_S
_TIME_SLACK_S = 0.25  # a key frame this late past the horizon still bounds its interpolation


@dataclass(frozen=True)
class LoggedFrame:
    """One key frame ready to be scored: its scene, and the logged ego's own plan and state."""

    sample_token: str
    scene_name: str
    frame_index: int  # the key frame's place in its scene
    scene: ScoringScene
    plan_T2: np.ndarray  # the ego's logged 3 s future, 6 waypoints at 0.5 s in its ego frame
    speed_mps: float  # the ego's speed now (the tracker's start)
    history: TrackedStates | None  # the logged ego's last 1.5 s at 10 Hz (HC); None at a scene's start


@dataclass(frozen=True)
class _Pose:
    x: float
    y: float
    yaw: float
    t_s: float


def _to_ego_xy(pose: _Pose, xy_N2: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    d = np.asarray(xy_N2, dtype=np.float64) - (pose.x, pose.y)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _to_ego_geometry(pose: _Pose, geometry: BaseGeometry) -> BaseGeometry:
    moved = affinity.translate(geometry, -pose.x, -pose.y)
    return affinity.rotate(moved, -pose.yaw, origin=(0, 0), use_radians=True)


def _resample(t_key: np.ndarray, values_KC: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, t_key, values_KC[:, c]) for c in range(values_KC.shape[1])], axis=1)


class NuScenesScenes:
    """The scoring scenes of a devkit-loaded dataroot's key frames; the map of each location is read once."""

    def __init__(self, nusc: NuScenes, dataroot: Path):
        self.nusc, self.dataroot = nusc, Path(dataroot)
        self._maps: dict[str, NuScenesMap] = {}
        self._scenes: dict[str, tuple[list[dict], list[_Pose]]] = {}

    # --- the ego ---------------------------------------------------------------------------------
    def _scene(self, scene_token: str) -> tuple[list[dict], list[_Pose]]:
        if scene_token not in self._scenes:
            samples = nus.scene_samples(self.nusc, self.nusc.get("scene", scene_token))
            poses = []
            for sample in samples:
                pose = nus.sample_ego_pose(self.nusc, sample)
                check_pose_finite(pose, sample["token"])
                yaw = yaw_of_matrix(quaternion_to_matrix(pose.rotation_wxyz))
                poses.append(_Pose(pose.translation[0], pose.translation[1], yaw, pose.timestamp_us / US_PER_S))
            self._scenes[scene_token] = (samples, poses)
        return self._scenes[scene_token]

    @staticmethod
    def _speeds(poses: list[_Pose]) -> np.ndarray:
        """Each key frame's speed: the centred difference of its neighbours' positions (one-sided at the
        ends). It reads the next pose, which is fine here: this is the scorer's truth, not a model input."""
        xy = np.array([(p.x, p.y) for p in poses])
        t = np.array([p.t_s for p in poses])
        if len(poses) < 2:
            return np.zeros(len(poses))
        return np.linalg.norm(np.gradient(xy, t, axis=0), axis=1)

    def frame(self, sample_token: str) -> LoggedFrame:
        """The key frame `sample_token`, which needs 6 later key frames in its scene (a full 3 s future)."""
        sample = self.nusc.get("sample", sample_token)
        samples, poses = self._scene(sample["scene_token"])
        k = next(i for i, s in enumerate(samples) if s["token"] == sample_token)
        scene_name = self.nusc.get("scene", sample["scene_token"])["name"]
        if k + FUTURE_STEPS >= len(samples):
            raise ValueError(f"sample {sample_token} (key frame {k} of the {len(samples)} of scene {scene_name}) "
                             f"has no full 3 s future to score")
        pose, speeds = poses[k], self._speeds(poses)
        plan = _to_ego_xy(pose, np.array([(p.x, p.y) for p in poses[k + 1 : k + 1 + FUTURE_STEPS]]))
        drivable, lanes, intersection = self._map_layers(sample["scene_token"], pose)
        scene = ScoringScene(self._agents(sample, pose), drivable, self._route(poses[k:], pose), lanes=lanes,
                             intersection=intersection)
        return LoggedFrame(sample_token, scene_name, k, scene, plan, float(speeds[k]),
                           self._history(poses, speeds, k))

    def _route(self, ahead: list[_Pose], pose: _Pose) -> np.ndarray:
        xy = np.array([(p.x, p.y) for p in ahead])
        last = ahead[-1].yaw
        beyond = xy[-1] + ROUTE_EXTENSION_M * np.array([math.cos(last), math.sin(last)])
        return _to_ego_xy(pose, np.vstack([xy, beyond]))

    def _history(self, poses: list[_Pose], speeds: np.ndarray, k: int) -> TrackedStates | None:
        if k == 0:
            return None
        past = poses[max(0, k - HISTORY_KEYFRAMES) : k + 1]
        t_key = np.array([p.t_s for p in past]) - past[-1].t_s
        t = np.arange(-round(-t_key[0] / TRACK_DT_S), 1) * TRACK_DT_S
        values = np.column_stack([[p.x for p in past], [p.y for p in past], np.unwrap([p.yaw for p in past]),
                                  speeds[max(0, k - HISTORY_KEYFRAMES) : k + 1]])
        fine = _resample(t_key, values, t)
        xy, yaw = _to_ego_xy(poses[k], fine[:, :2]), fine[:, 2] - poses[k].yaw
        yaw_rate = np.gradient(yaw, TRACK_DT_S)
        return TrackedStates(t, xy, yaw, fine[:, 3], np.gradient(fine[:, 3], TRACK_DT_S), fine[:, 3] * yaw_rate)

    # --- the agents ------------------------------------------------------------------------------
    def _agents(self, sample: dict, pose: _Pose) -> tuple[ScoredAgent, ...]:
        t = np.arange(round(HORIZON_S / TRACK_DT_S) + 1) * TRACK_DT_S
        agents = []
        for token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", token)
            if math.hypot(ann["translation"][0] - pose.x, ann["translation"][1] - pose.y) > AGENT_RANGE_M:
                continue
            category = self.nusc.get("category", self.nusc.get("instance", ann["instance_token"])["category_token"])
            track = self._track(ann, pose.t_s)  # (K, 4): t, x, y, yaw
            xy, yaw = self._future(track, t)
            speed = np.linalg.norm(np.gradient(xy, TRACK_DT_S, axis=0), axis=1)
            width, length, _ = ann["size"]
            agents.append(ScoredAgent(_to_ego_xy(pose, xy), yaw - pose.yaw, speed, float(length), float(width),
                                      not category["name"].startswith(STATIC_CATEGORY_PREFIXES)))
        return tuple(agents)

    def _track(self, ann: dict, t0_s: float) -> np.ndarray:
        """The instance's annotations while they bound the horizon, from the one before this (its last
        velocity, should this be the last) on: (K, 4) t, x, y, yaw."""

        def row(a: dict) -> tuple[float, float, float, float]:
            t = nus.sample_timestamp(self.nusc, self.nusc.get("sample", a["sample_token"])) / US_PER_S - t0_s
            return t, a["translation"][0], a["translation"][1], yaw_of_matrix(quaternion_to_matrix(a["rotation"]))

        rows = [row(self.nusc.get("sample_annotation", ann["prev"]))] if ann["prev"] else []
        while True:
            rows.append(row(ann))
            if rows[-1][0] >= HORIZON_S - _TIME_SLACK_S or not ann["next"]:
                break
            ann = self.nusc.get("sample_annotation", ann["next"])
        track = np.array(rows)
        track[:, 3] = np.unwrap(track[:, 3])
        return track

    @staticmethod
    def _future(track: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and headings at the times t (s after the key frame): interpolated between
        annotations, at the last velocity past the last one, standing where the instance has one only."""
        xy = _resample(track[:, 0], track[:, 1:3], t)
        yaw = np.interp(t, track[:, 0], track[:, 3])
        if len(track) >= 2:
            velocity = (track[-1, 1:3] - track[-2, 1:3]) / (track[-1, 0] - track[-2, 0])
            late = t > track[-1, 0]
            xy[late] = track[-1, 1:3] + (t[late] - track[-1, 0])[:, None] * velocity
        return xy, yaw

    # --- the map ---------------------------------------------------------------------------------
    def _map(self, scene_token: str) -> NuScenesMap:
        scene = self.nusc.get("scene", scene_token)
        location = check_name(self.nusc.get("log", scene["log_token"])["location"],
                              f"log.json: log {scene['log_token']} (scene {scene['name']}) field 'location'")
        if location not in self._maps:  # the location names the map file
            path = self.dataroot / MAP_EXPANSION_DIR / f"{location}.json"
            if not path.is_file():
                raise DataFormatError(f"{path}: no map expansion for location {location!r} (scene {scene['name']}): "
                                      f"the drivable area and the lanes come from it")
            try:
                self._maps[location] = NuScenesMap(str(self.dataroot), location)
            except (OSError, ValueError, KeyError, TypeError, IndexError, AssertionError) as exc:
                raise DataFormatError(f"{path}: not a readable nuScenes map expansion "
                                      f"({type(exc).__name__}: {exc})") from exc
        return self._maps[location]

    def _map_layers(self, scene_token: str, pose: _Pose
                    ) -> tuple[BaseGeometry, tuple[ScoredLane, ...], BaseGeometry | None]:
        """(drivable area, lanes, intersection) around the ego, in its frame."""
        nusc_map = self._map(scene_token)
        patch = (pose.x - MAP_PATCH_HALF_M, pose.y - MAP_PATCH_HALF_M, pose.x + MAP_PATCH_HALF_M,
                 pose.y + MAP_PATCH_HALF_M)
        records = nusc_map.get_records_in_patch(patch, ["drivable_area", "lane", "lane_connector", "road_segment"],
                                                mode="intersect")
        polygons = [nusc_map.extract_polygon(p) for token in records["drivable_area"]
                    for p in nusc_map.get("drivable_area", token)["polygon_tokens"]]
        if not polygons:
            raise DataFormatError(f"{self.dataroot / MAP_EXPANSION_DIR}: no drivable area within "
                                  f"{MAP_PATCH_HALF_M:.0f} m of the ego of scene {scene_token}")
        drivable = _to_ego_geometry(pose, unary_union(polygons).intersection(box(*patch)))
        lanes = []
        for layer in ("lane", "lane_connector"):
            tokens = [t for t in records[layer] if nusc_map.arcline_path_3.get(t)]  # some real ones have none
            for token, poses in nusc_map.discretize_lanes(tokens, CENTRELINE_RESOLUTION_M).items():
                line = np.asarray(poses, dtype=np.float64).reshape(-1, 3)[:, :2]
                length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
                if len(line) < 2 or length <= 0:
                    continue
                area = nusc_map.extract_polygon(nusc_map.get(layer, token)["polygon_token"]).area
                if not (math.isfinite(area) and area > 0):
                    raise DataFormatError(f"{self.dataroot / MAP_EXPANSION_DIR}: {layer} {token}: its polygon has "
                                          f"no area, so the lane has no width")
                lanes.append(ScoredLane(_to_ego_xy(pose, line), area / length))
        segments = [nusc_map.get("road_segment", t) for t in records["road_segment"]]
        junctions = [nusc_map.extract_polygon(r["polygon_token"]) for r in segments if r.get("is_intersection")]
        intersection = _to_ego_geometry(pose, unary_union(junctions)) if junctions else None
        return drivable, tuple(lanes), intersection
