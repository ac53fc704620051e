"""The simulated truth of one scene (`SceneSim`), whatever world version made it, and the boxes a
frame's voxelisation reads from it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occvla.core.meta_action import MetaAction
from occvla.sim.agents import Agent
from occvla.sim.causal_ego import StopCause
from occvla.sim.occupancy import Box
from occvla.sim.traffic_control import Controls, LightState
from occvla.sim.world import GROUND_TOP_Z, Layout

INTERSECTION_PROB = 0.6
INTERSECTION_MIN_X_M = 70.0
FEATURE_CAP_M = 80.0  # distances in the truth features are capped here ("nothing in view")


@dataclass(frozen=True)
class EgoTrack:
    """The ego at every simulation step (KEYFRAME_DT_S apart) from the start of its drive through the
    last written frame: what the CAN bus expansion (sim/can_bus.py) is sampled from. In the causal
    world the drive starts `first_frame_step` steps (the burn-in) before the first written frame; in
    version 1 at it (0). Within a step the speed changes at the constant `accels[k]` (never below 0)."""

    poses: tuple[tuple[float, float, float], ...]  # (x, y, yaw) in the layout's frame, one per step
    speeds: tuple[float, ...]  # m/s along the path, one per step
    accels: tuple[float, ...]  # m/s^2 applied from step k to k + 1 (the last: from the last frame on)
    first_frame_step: int

    def __post_init__(self) -> None:
        assert len(self.poses) == len(self.speeds) == len(self.accels) >= 1
        assert 0 <= self.first_frame_step < len(self.poses)


@dataclass
class SceneSim:
    scene_index: int
    layout: Layout
    ego_poses: list[tuple[float, float, float]]  # per frame (x, y, yaw), global
    ego_speeds: list[float]
    agents: list[Agent]  # each with .history per frame
    intents: list[MetaAction]  # per frame
    features: list[dict[str, float]]  # per frame: true visible scene features
    num_frames: int
    world_version: int = 1
    controls: Controls | None = None  # version 2: speed signs, the light or stop sign
    light_states: list[LightState | None] | None = None  # version 2: per frame, the light's state
    causes: list[StopCause | None] | None = None  # version 2: per frame, what the ego reacted to
    ego_track: EgoTrack | None = None  # every simulation step, burn-in included (the CAN bus is written from it)


def scene_rng(seed: int, scene_index: int) -> np.random.Generator:
    return np.random.default_rng([seed, scene_index, 0x5CE4E])


def frame_boxes(sim: SceneSim, frame: int) -> list[Box]:
    """Static structures and every agent's box at `frame`; agent i owns instance id i + 1."""
    boxes = [Box(s.cx, s.cy, 0.0, s.length_x, s.width_y, s.z0, s.z1, s.cls, 0) for s in sim.layout.structures]
    for i, a in enumerate(sim.agents):
        x, y, yaw, _ = a.history[frame]
        w, length, h = a.cls.size_wlh
        boxes.append(Box(x, y, yaw, length, w, GROUND_TOP_Z, GROUND_TOP_Z + h, a.cls.occ_class, i + 1))
    return boxes
