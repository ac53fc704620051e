"""The causal world (version 2) as a live simulation the ego drives in: the scene's layout, regulation
and agents, stepped 0.5 s at a time around an ego whose pose comes from outside (a policy's plan as
the bicycle model drove it), so the other agents react to where the ego actually is.

One step is exactly `scenario_causal.simulate_causal_scene`'s, with the ego given as a pose and a
speed: the traffic is regulated (limits, the light, the stop sign), every agent steps with the ego as
an obstacle (IDM following it as a lead where it is in the agent's lane), the zebra's pedestrians are
triggered by the ego's distance to the zebra (they never step out in front of a car closer than
`PED_YIELD_DISTANCE_M`), and the light cycles with the clock. The crossing road's queues hold at their
stop lines and oncoming traffic does not yield to a turning ego: that is the world's rule, a policy
has to wait for it (the causal ego does).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from occvla.constants import EGO_LENGTH_M, KEYFRAME_DT_S
from occvla.sim.agents import Agent, AgentArrays, step_agent
from occvla.sim.causal_ego import CausalEgo
from occvla.sim.drawn_boxes import frame_drawing
from occvla.sim.occupancy import voxelise
from occvla.sim.scenario_causal import regulate_agents, start_causal_scene
from occvla.sim.scene_sim import SceneSim, frame_boxes
from occvla.sim.synth_scene import JPEG_QUALITY, sensors_for
from occvla.sim.traffic_control import Controls, LightState
from occvla.sim.world import Layout

Pose = tuple[float, float, float]  # global (x, y, yaw)


@dataclass
class LiveWorld:
    """Everything but the ego: agents (each with its per-step `history`), the clock, who stood at the
    stop sign. `ego_poses` / `ego_speeds` are the ego's per step, as the loop reports them."""

    seed: int
    scene_index: int
    layout: Layout
    controls: Controls
    agents: list[Agent]
    t_s: float = 0.0
    stood: dict[int, float] = field(default_factory=dict)
    ego_poses: list[Pose] = field(default_factory=list)
    ego_speeds: list[float] = field(default_factory=list)
    _t0: float = 0.0  # the clock at step 0 (the route starts after the burn-in)

    @property
    def step_index(self) -> int:
        return len(self.ego_poses) - 1

    def light_state(self) -> LightState | None:
        return None if self.controls.light is None else self.controls.light.state(self.t_s)

    def regulate(self) -> None:
        """The traffic's stop points and desired speeds for the current time (before anyone moves)."""
        regulate_agents(self.agents, self.controls, self.layout, self.t_s, self.stood)

    def step_agents(self, ego_before: Pose, ego_speed_before: float, ego_on_main_road: bool) -> None:
        """Every agent 0.5 s on, around the ego as it was at the start of the step (the sim's order)."""
        extra = [(ego_before[0], ego_before[1], EGO_LENGTH_M, ego_speed_before)]
        to_cw = self.layout.crosswalk_x - ego_before[0] if ego_on_main_road else -1.0
        arrays = AgentArrays(self.agents)
        for a in self.agents:
            step_agent(a, self.agents, extra, KEYFRAME_DT_S, to_cw, arrays)
            a.record()
        self.t_s += KEYFRAME_DT_S

    def record_ego(self, pose: Pose, speed: float) -> None:
        self.ego_poses.append(tuple(float(v) for v in pose))
        self.ego_speeds.append(float(speed))

    def as_scene_sim(self) -> SceneSim:
        """A view of the steps so far as the renderer reads a scene (frame k = step k)."""
        n = len(self.ego_poses)
        light = [None if self.controls.light is None else self.controls.light.state(k * KEYFRAME_DT_S + self._t0)
                 for k in range(n)]
        return SceneSim(self.scene_index, self.layout, self.ego_poses, self.ego_speeds, self.agents, [], [], n,
                        world_version=2, controls=self.controls, light_states=light, causes=None)

    def copy_for_rollout(self) -> LiveWorld:
        """The agents and clock, without histories: a privileged look-ahead that changes nothing here."""
        agents = [dataclasses.replace(a, history=[]) for a in self.agents]
        return LiveWorld(self.seed, self.scene_index, self.layout, self.controls, agents, self.t_s, dict(self.stood))


def copy_causal_ego(ego: CausalEgo) -> CausalEgo:
    """A copy of the causal ego that can be stepped without touching the original (the layout and
    controls are frozen and shared; the step log and pose list are not needed by a look-ahead)."""
    twin = copy.copy(ego)
    twin.lc = copy.copy(ego.lc)
    twin.log, twin.poses = [], []
    return twin


def step_causal_ego(ego: CausalEgo, agents: list[Agent], layout: Layout) -> None:
    """The world's own ego, one step, as `simulate_causal_scene` steps it."""
    ego.step(agents)
    if layout.intersection_x is not None and ego.phase == "main":
        ego.route = layout.lane_turns[ego.lane]  # the route is the arrow of the lane it drives in


@dataclass
class RouteStart:
    world: LiveWorld
    expert: CausalEgo  # the world's ego at the route's start (the expert policy drives a copy on)
    history: list[Pose]  # the ego's poses before the start (oldest first) and at it


def start_route_world(seed: int, scene_index: int, scene_frames: int) -> RouteStart:
    """The scene after its burn-in, driven by the world's own ego: where the written frame 0 of
    `simulate_causal_scene(seed, scene_index, scene_frames)` is (a drive already under way)."""
    start = start_causal_scene(seed, scene_index, scene_frames)
    world = LiveWorld(seed, scene_index, start.layout, start.controls, start.agents)
    ego = start.ego
    for a in world.agents:
        a.record()
    for _ in range(start.burn_in):
        before, v_before, main = (ego.x, ego.y, ego.yaw), ego.v, ego.phase == "main"
        world.regulate()
        step_causal_ego(ego, world.agents, world.layout)
        world.step_agents(before, v_before, main)
        assert abs(world.t_s - ego.t_s) < 1e-9
    for a in world.agents:  # the route's step 0 is the burn-in's last step
        a.history[:] = a.history[-1:]
    world._t0 = world.t_s
    world.record_ego((ego.x, ego.y, ego.yaw), ego.v)
    return RouteStart(world, ego, list(ego.poses))


def render_cameras(world: LiveWorld, image_wh: tuple[int, int]) -> list[np.ndarray]:
    """The six cameras (CAMERA_NAMES order) from the ego's current pose with the agents where they are
    now, as `occvla synth` writes them: rendered, then JPEG-encoded at the world's quality and decoded
    (the model was trained on the JPEGs)."""
    sim = world.as_scene_sim()
    k = world.step_index
    pose = world.ego_poses[k]
    semantics, _ = voxelise(world.layout, pose, frame_boxes(sim, k))
    obs = sensors_for(image_wh).observe(semantics, world.layout, pose, None, None, frame_drawing(sim, k))
    decoded = []
    for rgb in obs.images:
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=JPEG_QUALITY)
        buf.seek(0)
        decoded.append(np.asarray(Image.open(buf).convert("RGB")))
    return decoded


def on_main_road(layout: Layout, pose: Pose) -> bool:
    """Still on the main road's approach (not turned onto the crossing road): what triggers the zebra."""
    return abs(pose[1]) <= max(-layout.road_right_y, layout.road_left_y) and abs(math.sin(pose[2])) < 0.7
