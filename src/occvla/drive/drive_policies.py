"""The policies `occvla drive` can drive, each one row of its table. Every 0.5 s a policy gets the ego's
observation (`DriveObservation`) and returns a 3 s plan of 6 waypoints in the current ego frame; the
loop tracks it with the bicycle model. Only the expert reads the world's state.

- expert: the world's own causal ego (`sim.causal_ego.CausalEgo`, privileged: it sees every agent,
  the light's timer, the stop points). Its plan is its own 3 s look-ahead: a copy of it and of the
  agents simulated 6 steps on; the copy's poses are the waypoints, tracked like anyone else's.
- cv: constant velocity (eval.baselines), the ego's current velocity held for 3 s.
- admlp: the ego-status MLP (eval.ego_status_planner, AD-MLP), fitted on the expert's drives of a
  training world seed (not the evaluation's): history, velocity, acceleration -> waypoints.
- an OccVLA checkpoint (models.policy.OccVLAPolicy): the six cameras rendered from the ego's actual
  pose, the CoT prompt of its past meta action (labelled from the history by `prepare`'s labeller, as
  `occvla predict` does), ego history / velocity / acceleration -> CoT text, meta action -> planning head.

Shape legend: T waypoints (6 at 0.5 s), 2 = (x forward, y left) metres in the current ego frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS, KEYFRAME_DT_S
from occvla.data.batch import Observation
from occvla.data.cot import cot_prompt
from occvla.data.labeller import LabellerConfig, label_past_meta_action
from occvla.data.processor import normalize_views, pad_prompts
from occvla.drive.live_world import LiveWorld, Pose, copy_causal_ego, step_causal_ego
from occvla.eval.baselines import constant_velocity_BT2
from occvla.eval.ego_status_planner import EgoStatusPlanner, EgoStatusPlannerConfig, train_ego_status_planner
from occvla.eval.predict import processor_for
from occvla.models.policy import OccVLAPolicy
from occvla.sim.causal_ego import CausalEgo
from occvla.sim.occupancy import global_to_ego_xy
from occvla.sim.scenario_causal import simulate_causal_scene


@dataclass(frozen=True)
class DriveObservation:
    """What the ego knows at a step (ego frame of its current pose: x forward, y left)."""

    t_s: float
    pose: Pose  # global; for the expert's bookkeeping and the pictures, not given to learned policies
    speed_mps: float
    history_T2: np.ndarray  # (4, 2): t = -2.0 ... -0.5 s, oldest first
    velocity_2: np.ndarray  # backward difference over the last 0.5 s, as `prepare` computes it
    acceleration_2: np.ndarray
    images: list[np.ndarray] | None  # the six cameras (CAMERA_NAMES order) when the policy needs them
    world: LiveWorld  # privileged: only the expert reads it


@dataclass(frozen=True)
class PolicyPlan:
    waypoints_T2: np.ndarray
    meta_action: str | None = None  # "velocity, direction" where the policy states one
    text: str | None = None  # the chain of thought / the expert's reason


class DrivePolicy(Protocol):
    name: str
    needs_images: bool

    def plan(self, obs: DriveObservation) -> PolicyPlan: ...


def ego_frame_kinematics(poses: list[Pose]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(history (4, 2), velocity, acceleration) in the ego frame of the last pose, as `prepare`'s
    trajectory window computes them from the key-frame poses (backward differences)."""
    if len(poses) < HISTORY_STEPS + 1:
        raise ValueError(f"need {HISTORY_STEPS + 1} poses (history and the current one), got {len(poses)}")
    current = poses[-1]
    xy = np.array([p[:2] for p in poses[-(HISTORY_STEPS + 1):]])
    lx, ly = global_to_ego_xy(current, xy[:, 0], xy[:, 1])
    local = np.stack([lx, ly], axis=1)
    velocity = (local[-1] - local[-2]) / KEYFRAME_DT_S
    acceleration = (velocity - (local[-2] - local[-3]) / KEYFRAME_DT_S) / KEYFRAME_DT_S
    return local[:HISTORY_STEPS], velocity, acceleration


# --- expert ------------------------------------------------------------------------------------
@dataclass
class ExpertPolicy:
    """The world's causal ego, driving on from the route's start (`RouteStart.expert`)."""

    ego: CausalEgo
    name: str = "expert"
    needs_images: bool = False

    def plan(self, obs: DriveObservation) -> PolicyPlan:
        world = obs.world
        lay = world.layout
        # the real step first (the agents were regulated for this time by the loop), then a look-ahead
        before, v_before, main = (self.ego.x, self.ego.y, self.ego.yaw), self.ego.v, self.ego.phase == "main"
        step_causal_ego(self.ego, world.agents, lay)
        future = [(self.ego.x, self.ego.y)]
        cause = self.ego.cause
        ahead = world.copy_for_rollout()
        ahead.step_agents(before, v_before, main)
        twin = copy_causal_ego(self.ego)
        for _ in range(FUTURE_STEPS - 1):
            ahead.regulate()
            pose, v, twin_main = (twin.x, twin.y, twin.yaw), twin.v, twin.phase == "main"
            step_causal_ego(twin, ahead.agents, lay)
            ahead.step_agents(pose, v, twin_main)
            future.append((twin.x, twin.y))
        reason = "free road" if cause is None else f"{cause.kind.replace('_', ' ')} {cause.distance_m:.0f} m"
        return PolicyPlan(expert_waypoints(obs.pose, before[:2], np.array(future)), None, reason)


EXPERT_STAND_STEP_M = 0.05  # the expert moving less than this in a 0.5 s step (0.1 m/s, the stop test's speed) stands


def expert_waypoints(car_pose: Pose, expert_before_xy: tuple[float, float], expert_future_T2: np.ndarray) -> np.ndarray:
    """The expert's next 6 positions (global) as the car's plan (car frame), with its stands kept stands.

    The car follows the expert's positions, so the lag it drives with is closed as it goes; but where
    the expert stands, its position is a few centimetres off the car (to a side, or behind): as a
    target, that is a short path the tracker drives at the speed its length implies, and the car
    creeps at 0.1-0.4 m/s while the expert stands (it never stopped at route w101-s0011's stop sign).
    A step in which the expert stands is a step in which the car stands: that waypoint repeats the
    previous one (the car's own position for the first)."""
    lx, ly = global_to_ego_xy(car_pose, expert_future_T2[:, 0], expert_future_T2[:, 1])
    targets_T2 = np.stack([lx, ly], axis=1)
    moved_T = np.linalg.norm(np.diff(np.vstack([expert_before_xy, expert_future_T2]), axis=0), axis=1)
    waypoints_T2 = targets_T2.copy()
    previous = np.zeros(2)
    for k, moved in enumerate(moved_T):
        if moved < EXPERT_STAND_STEP_M:
            waypoints_T2[k] = previous
        previous = waypoints_T2[k]
    return waypoints_T2


# --- constant velocity -----------------------------------------------------------------------------
@dataclass
class ConstantVelocityPolicy:
    name: str = "cv"
    needs_images: bool = False

    def plan(self, obs: DriveObservation) -> PolicyPlan:
        velocity = torch.tensor(obs.velocity_2, dtype=torch.float64)[None]
        return PolicyPlan(constant_velocity_BT2(velocity)[0].numpy())


# --- AD-MLP ------------------------------------------------------------------------------------------
ADMLP_TRAIN_SEED = 0  # the world seed the demo trains on; evaluation seeds must differ
ADMLP_TRAIN_SCENES = 24


@dataclass(frozen=True)
class EgoStatusFrame:
    """The fields of a prepared FrameRecord the ego-status planner reads (`ego_status_values`)."""

    ego_history: tuple[tuple[float, float], ...]
    history_valid: tuple[bool, ...]
    velocity: tuple[float, float]
    acceleration: tuple[float, float]
    ego_future: tuple[tuple[float, float], ...]
    future_valid: tuple[bool, ...]


def expert_drive_frames(world_seed: int, scenes: int) -> list[EgoStatusFrame]:
    """Every key frame with a full history and future of the causal ego's drives in `scenes` scenes."""
    frames = []
    for scene in range(scenes):
        sim = simulate_causal_scene(world_seed, scene, 40)
        poses = sim.ego_poses
        for k in range(HISTORY_STEPS, len(poses) - FUTURE_STEPS):
            history, velocity, acceleration = ego_frame_kinematics(poses[: k + 1])
            future = np.array([p[:2] for p in poses[k + 1 : k + 1 + FUTURE_STEPS]])
            fx, fy = global_to_ego_xy(poses[k], future[:, 0], future[:, 1])
            frames.append(EgoStatusFrame(tuple(map(tuple, history.tolist())), (True,) * HISTORY_STEPS,
                                         tuple(velocity.tolist()), tuple(acceleration.tolist()),
                                         tuple(zip(fx.tolist(), fy.tolist(), strict=True)), (True,) * FUTURE_STEPS))
    return frames


@dataclass
class AdMlpPolicy:
    planner: EgoStatusPlanner
    train_seed: int
    name: str = "admlp"
    needs_images: bool = False

    @classmethod
    def fit(cls, train_seed: int = ADMLP_TRAIN_SEED, scenes: int = ADMLP_TRAIN_SCENES,
            config: EgoStatusPlannerConfig | None = None) -> AdMlpPolicy:
        config = config or EgoStatusPlannerConfig()
        return cls(train_ego_status_planner(expert_drive_frames(train_seed, scenes), config), train_seed)

    def plan(self, obs: DriveObservation) -> PolicyPlan:
        status = [*obs.history_T2.ravel(), *([1.0] * HISTORY_STEPS), *obs.velocity_2, *obs.acceleration_2]
        with torch.no_grad():
            plan = self.planner(torch.tensor([status], dtype=torch.float32))[0]
        return PolicyPlan(plan.double().numpy())


# --- OccVLA ------------------------------------------------------------------------------------------
@dataclass
class OccVLADrivePolicy:
    policy: OccVLAPolicy
    name: str = "occvla"
    needs_images: bool = True
    labeller: LabellerConfig = field(default_factory=LabellerConfig)

    @classmethod
    def load(cls, checkpoint: Path, device: str = "cpu") -> OccVLADrivePolicy:
        return cls(OccVLAPolicy.from_pretrained(Path(checkpoint), device=device), name=f"occvla:{Path(checkpoint).name}")

    def observation(self, obs: DriveObservation) -> tuple[Observation, str]:
        """The model's input for this step, as `occvla predict` builds it from six images and an ego state."""
        if obs.images is None:
            raise ValueError("an OccVLA policy needs the six camera images")
        processor = processor_for(self.policy)
        size = processor.image_size
        views = np.stack([_resized(img, size) for img in obs.images])
        past = label_past_meta_action(obs.history_T2, obs.velocity_2, self.labeller)
        prompt = cot_prompt(past)
        ids, mask = pad_prompts([processor.encode_prompt(prompt, where="drive prompt")], processor.pad_token_id)
        observation = Observation(
            images_BVCHW=normalize_views(views)[None],
            prompt_ids_BP=ids,
            prompt_mask_BP=mask,
            ego_history_BT2=torch.tensor(obs.history_T2[None], dtype=torch.float32),
            history_valid_BT=torch.ones(1, HISTORY_STEPS, dtype=torch.bool),
            velocity_B2=torch.tensor(obs.velocity_2[None], dtype=torch.float32),
            acceleration_B2=torch.tensor(obs.acceleration_2[None], dtype=torch.float32),
        )
        return observation, prompt

    def plan(self, obs: DriveObservation) -> PolicyPlan:
        observation, _ = self.observation(obs)
        device = next(self.policy.model.parameters()).device
        with torch.inference_mode():
            pred = self.policy.model.predict(observation.to(device))
        action = pred.meta_actions[0]
        return PolicyPlan(pred.waypoints_BT2[0].double().cpu().numpy(),
                          f"{action.velocity.text}, {action.direction.text}", pred.texts[0])


def _resized(rgb: np.ndarray, size: int) -> np.ndarray:
    """As `data.images.read_rgb` resizes a camera JPEG for the model (squashed to a square, bilinear)."""
    from PIL import Image

    image = Image.fromarray(rgb)
    if image.size != (size, size):
        image = image.resize((size, size), Image.BILINEAR)
    return np.asarray(image)


def policy_by_name(name: str, device: str = "cpu", admlp_train_seed: int = ADMLP_TRAIN_SEED) -> DrivePolicy:
    """`expert`, `cv`, `admlp`, or a path to an OccVLA checkpoint (a run, checkpoints root or step folder)."""
    if name == "cv":
        return ConstantVelocityPolicy()
    if name == "admlp":
        return AdMlpPolicy.fit(admlp_train_seed)
    if name == "expert":
        raise ValueError("the expert is built per route (it is the world's own ego): use ExpertPolicy")
    path = Path(name)
    if not path.exists():
        raise ValueError(f"--policy {name!r}: not one of expert, cv, admlp and no checkpoint folder of that name")
    return OccVLADrivePolicy.load(path, device)

