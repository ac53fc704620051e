"""Collision rate of the planned ego box against the other agents' ground-truth future boxes.

Shape legend: B frames, T future waypoints (6 at 0.5 s), N agents per frame (padded), 5 = box fields
`AGENT_BOX_FIELDS`, all in the *current* ego frame (x forward, y left, metres, yaw radians, origin
the rear axle, where nuScenes' ego pose sits).

What is computed, per frame b and waypoint t, depends on the `CollisionConvention`:
  * EXACT (this project's own check): c[b, t] = the ego box (length x width from `CollisionConfig`,
    centred on waypoint t, i.e. on the rear axle, unless `ego_center_offset_m` shifts it forward;
    yaw from the trajectory's direction of travel) overlaps the box of a valid agent at time t, by
    an exact oriented-rectangle test.
  * UNIAD, VAD (the field's check, `bev_raster`): the axis-aligned ego box 0.5 m ahead of the
    *LIDAR_TOP position* is rasterised on a 0.5 m BEV grid of 200 x 200 cells centred on the
    current lidar, the agents' boxes are filled in with cv2's rule, and c[b, t] = an ego cell is an
    agent cell. UniAD and VAD plan the lidar's path (UniAD `get_sdc_planning_label`, VAD's converter
    `get_global_sensor_pose`); our waypoints are the rear axle's, so the lidar is placed at
    waypoint + R(yaw_t) * (lidar offset), yaw from the direction of travel, for the plan and the
    recorded future alike. The two differ only in the raster's row order (VAD indexes rows from the
    front, which moves the rounding) and in which agents they draw (`occvla.eval.collision_agents`).
  With `exclude_steps_where_gt_collides` (default, as ST-P3, UniAD and VAD do): c[b, t] is forced to
  0 where the recorded (ground-truth) ego trajectory itself collides at t under the same check —
  annotation noise — while frame b still counts in the denominator, like the reference code.

Horizon conventions, each over its own frame set (`PlanningFrameSet`, as for L2):
  * **UniAD style** `rate_at_horizon`: (1/N) sum_b c[b, T] over all N frames given, c[b, t] = 0 where
    waypoint t is missing. (UniAD `planning_metrics.py`: `obj_box_col / total` per step, reported at
    1.0/2.0/3.0 s; `total` counts every frame, and a missing step adds nothing because its occupancy
    is filled with the ignore index 255, so the ground truth "collides" there and the step is excluded.)
  * **ST-P3 style** `rate_mean_of_steps_upto_horizon`: (1/T) sum_{t<=T} (1/N_f) sum_b c[b, t] over the
    N_f frames with a full valid future — the mean of the per-step rates up to T. (ST-P3 `metrics.py` /
    VAD `metric_stp3.py` evaluate the slice `[:cur_time]` of `fut_valid_flag` frames and take the mean
    of the per-step collision indicators.) This is *not* "any collision up to T": one frame colliding
    at one step contributes 1/T, not 1.
  * **Any-collision** `rate_any_upto_horizon`: (1/N_f) sum_b max_{t<=T} c[b, t] over the full-future
    frames — BEV-Planner's corrected definition (one collision anywhere on the horizon is one collided
    frame); reported beside the two legacy conventions because it is the one that reads as a probability.

Why EXACT exists beside the field's check: the raster's never-rotated ego box and half-cell
rounding make even the recorded human trajectory "collide" (PARA-Drive measured 0.36-0.96 %);
EXACT is the geometry, UNIAD / VAD are what published tables can be compared with.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import torch

from occvla.config_validation import check_bool_fields, positive_number, require_enum
from occvla.constants import EGO_LENGTH_M, EGO_WIDTH_M, FUTURE_STEPS
from occvla.metrics.accumulator import PERCENT, SumAccumulator
from occvla.metrics.bev_raster import raster_collisions
from occvla.metrics.boxes import box_corners, boxes_overlap, headings_from_trajectory
from occvla.metrics.horizons import HORIZON_WAYPOINTS, HorizonValues
from occvla.metrics.planning import check_trajectories, full_future_frames

AGENT_BOX_FIELDS: tuple[str, ...] = ("x", "y", "length", "width", "yaw")
_X, _Y, _LENGTH, _WIDTH, _YAW = range(len(AGENT_BOX_FIELDS))


class CollisionConvention(StrEnum):
    """Which collision check (see the module docstring); the value is what configs and JSON hold."""

    EXACT = "exact"
    UNIAD = "uniad"
    VAD = "vad"

    @property
    def rasterised(self) -> bool:
        return self is not CollisionConvention.EXACT

    @property
    def caption(self) -> str:
        """One sentence for a table's legend: what the collision columns checked."""
        return _CAPTIONS[self]


_RASTER = "the axis-aligned ego box 0.5 m ahead of the lidar, on ST-P3's 0.5 m BEV raster of 200 x 200 cells"
_CAPTIONS = {
    CollisionConvention.EXACT: "exact: the oriented ego box on each waypoint (rear axle), exact overlap "
    "with every annotated agent's box at that time",
    CollisionConvention.UNIAD: f"UniAD: {_RASTER}, against the future boxes of vehicles "
    "(car, truck, bus, trailer, construction vehicle, motorcycle, bicycle)",
    CollisionConvention.VAD: f"VAD: {_RASTER} (rows counted from the front), against the vehicles and "
    "pedestrians annotated now (with lidar points, under 15 m sideways and 30 m fore / aft of the lidar) "
    "at their future poses",
}


@dataclass(frozen=True)
class CollisionConfig:
    convention: CollisionConvention = CollisionConvention.EXACT
    ego_length_m: float = EGO_LENGTH_M
    ego_width_m: float = EGO_WIDTH_M
    # EXACT only: forward shift of the box centre from the waypoint (0: the rear axle is the centre).
    # The raster conventions fix theirs (0.5 m ahead of the lidar).
    ego_center_offset_m: float = 0.0
    # A step shorter than this between waypoints keeps the previous heading (vehicle standing).
    min_motion_for_heading_m: float = 0.05
    exclude_steps_where_gt_collides: bool = True

    def __post_init__(self) -> None:
        owner = "CollisionConfig"
        require_enum(owner, "convention", self.convention, CollisionConvention)
        for name in ("ego_length_m", "ego_width_m", "min_motion_for_heading_m"):
            positive_number(owner, name, getattr(self, name))
        check_bool_fields(self)
        if self.convention.rasterised and self.ego_center_offset_m != 0.0:
            raise ValueError(
                f"CollisionConfig.ego_center_offset_m applies to the exact convention only, got "
                f"{self.ego_center_offset_m} with {self.convention.value!r} (its box sits 0.5 m ahead of the lidar)"
            )


def _agent_corners(agent_boxes_BTN5: torch.Tensor) -> torch.Tensor:
    return box_corners(
        agent_boxes_BTN5[..., [_X, _Y]],
        agent_boxes_BTN5[..., _LENGTH],
        agent_boxes_BTN5[..., _WIDTH],
        agent_boxes_BTN5[..., _YAW],
    )


def ego_collisions(
    traj_BT2: torch.Tensor,
    agent_boxes_BTN5: torch.Tensor,
    agent_valid_BTN: torch.Tensor,
    config: CollisionConfig,
    lidar_xy_B2: torch.Tensor | None = None,
) -> torch.Tensor:
    """(B, T) bool: the ego driven along `traj_BT2` (rear axle) collides with a valid agent at step t.

    `lidar_xy_B2`, the LIDAR_TOP position in the ego frame, is needed by the raster conventions."""
    yaw_BT = headings_from_trajectory(traj_BT2, config.min_motion_for_heading_m)
    cos_BT, sin_BT = torch.cos(yaw_BT), torch.sin(yaw_BT)
    if not config.convention.rasterised:
        center_BT2 = traj_BT2 + config.ego_center_offset_m * torch.stack([cos_BT, sin_BT], dim=-1)
        size_BT = torch.ones_like(yaw_BT)
        ego_BT42 = box_corners(center_BT2, size_BT * config.ego_length_m, size_BT * config.ego_width_m, yaw_BT)
        overlap_BTN = boxes_overlap(ego_BT42.unsqueeze(2), _agent_corners(agent_boxes_BTN5)) & agent_valid_BTN
        return overlap_BTN.any(dim=-1)
    assert lidar_xy_B2 is not None, "the raster conventions need the lidar position (checked in update)"
    lx, ly = lidar_xy_B2[:, None, 0], lidar_xy_B2[:, None, 1]  # (B, 1)
    # The lidar rides on the car: at waypoint t it sits at p_t + R(yaw_t) (lx, ly).
    lidar_x_BT = traj_BT2[..., 0] + cos_BT * lx - sin_BT * ly
    lidar_y_BT = traj_BT2[..., 1] + sin_BT * lx + cos_BT * ly
    # BEV (forward, right) relative to the current lidar.
    lidar_fr_BT2 = torch.stack([lidar_x_BT - lx, -(lidar_y_BT - ly)], dim=-1)
    corners_BTN42 = _agent_corners(agent_boxes_BTN5)
    corners_fr_BTN42 = torch.stack(
        [corners_BTN42[..., 0] - lx[..., None, None], -(corners_BTN42[..., 1] - ly[..., None, None])], dim=-1
    )
    return raster_collisions(
        lidar_fr_BT2, corners_fr_BTN42, agent_valid_BTN, config.ego_length_m, config.ego_width_m,
        rows_from_front=config.convention is CollisionConvention.VAD,
    )


def _check_agents(agent_boxes_BTN5: torch.Tensor, agent_valid_BTN: torch.Tensor, batch: int) -> None:
    if (
        agent_boxes_BTN5.ndim != 4
        or tuple(agent_boxes_BTN5.shape[:2]) != (batch, FUTURE_STEPS)
        or (agent_boxes_BTN5.shape[-1] != len(AGENT_BOX_FIELDS))
    ):
        raise ValueError(
            f"agent_boxes_BTN5 must have shape ({batch}, {FUTURE_STEPS}, N, {len(AGENT_BOX_FIELDS)}) "
            f"with fields {AGENT_BOX_FIELDS}, got {tuple(agent_boxes_BTN5.shape)}"
        )
    if agent_valid_BTN.dtype != torch.bool or agent_valid_BTN.shape != agent_boxes_BTN5.shape[:3]:
        raise ValueError(
            f"agent_valid_BTN must be bool of shape {tuple(agent_boxes_BTN5.shape[:3])}, "
            f"got {agent_valid_BTN.dtype} {tuple(agent_valid_BTN.shape)}"
        )
    valid_boxes = agent_boxes_BTN5[agent_valid_BTN]
    if not torch.isfinite(valid_boxes).all():
        raise ValueError("agent_boxes_BTN5 holds non-finite values in valid boxes")
    if (valid_boxes[:, [_LENGTH, _WIDTH]] <= 0).any():
        raise ValueError("agent_boxes_BTN5 holds a valid box with length or width <= 0")


@dataclass(frozen=True)
class CollisionResult:
    """Collision rates in percent; None when no frame was scored. See the module docstring."""

    rate_mean_of_steps_upto_horizon_pct: HorizonValues | None  # ST-P3 style, full-future frames
    rate_at_horizon_pct: HorizonValues | None  # UniAD style, every frame (num_frames_uniad)
    rate_any_upto_horizon_pct: HorizonValues | None  # BEV-Planner style, full-future frames
    rate_per_waypoint_pct: tuple[float, ...] | None  # per-step rate over the full-future frames
    num_frames: int  # full-future frames
    num_gt_colliding_steps: int  # valid steps (any frame) excluded because the recorded trajectory collides there
    convention: CollisionConvention  # which check produced these rates (tables print its caption)
    rate_per_waypoint_uniad_pct: tuple[float, ...] | None = None  # per-step collisions / num_frames_uniad
    # Every frame given to `update`; None only when read back from an evaluation written before UniAD's
    # frame set was scored (its rate_at_horizon_pct is then over the num_frames full-future frames).
    num_frames_uniad: int | None = None


def _check_lidar(lidar_xy_B2: torch.Tensor | None, batch: int, convention: CollisionConvention) -> None:
    if lidar_xy_B2 is None:
        raise ValueError(
            f"the {convention.value!r} collision convention needs lidar_xy_B2 (the LIDAR_TOP position in the "
            "ego frame, per frame)"
        )
    if lidar_xy_B2.shape != (batch, 2) or not torch.isfinite(lidar_xy_B2).all():
        raise ValueError(f"lidar_xy_B2 must be finite of shape ({batch}, 2), got {tuple(lidar_xy_B2.shape)}")


class CollisionMetric(SumAccumulator):
    def __init__(self, config: CollisionConfig | None = None, process_group=None, sync: bool = True) -> None:
        super().__init__(process_group, sync)
        self.config = config if config is not None else CollisionConfig()
        self._add_state("collided_T", torch.zeros(FUTURE_STEPS, dtype=torch.int64))
        # any_upto_T[t]: frames with a collision at some step <= t (index t = waypoint t + 1).
        self._add_state("any_upto_T", torch.zeros(FUTURE_STEPS, dtype=torch.int64))
        self._add_state("num_frames", torch.zeros((), dtype=torch.int64))
        self._add_state("collided_uniad_T", torch.zeros(FUTURE_STEPS, dtype=torch.int64))  # every frame
        self._add_state("num_frames_uniad", torch.zeros((), dtype=torch.int64))
        self._add_state("gt_colliding_steps", torch.zeros((), dtype=torch.int64))

    def update(
        self,
        pred_BT2: torch.Tensor,
        gt_BT2: torch.Tensor,
        future_valid_BT: torch.Tensor,
        agent_boxes_BTN5: torch.Tensor,
        agent_valid_BTN: torch.Tensor,
        lidar_xy_B2: torch.Tensor | None = None,
    ) -> None:
        """`lidar_xy_B2`: the LIDAR_TOP position in each frame's ego frame; the raster conventions need it."""
        check_trajectories(pred_BT2, gt_BT2, future_valid_BT)
        _check_agents(agent_boxes_BTN5, agent_valid_BTN, gt_BT2.shape[0])
        if self.config.convention.rasterised:
            _check_lidar(lidar_xy_B2, gt_BT2.shape[0], self.config.convention)
        self._follow(gt_BT2.device)
        # Padding at missing steps may be non-finite; those steps are masked below whatever they hold.
        pred, gt = (torch.nan_to_num(t.double(), nan=0.0, posinf=0.0, neginf=0.0) for t in (pred_BT2, gt_BT2))
        boxes = agent_boxes_BTN5.double()
        lidar = None if lidar_xy_B2 is None else lidar_xy_B2.double()
        # A missing step never counts (UniAD: its 255-filled occupancy makes the ground truth "collide").
        collided_BT = ego_collisions(pred, boxes, agent_valid_BTN, self.config, lidar) & future_valid_BT
        if self.config.exclude_steps_where_gt_collides:
            gt_collided_BT = ego_collisions(gt, boxes, agent_valid_BTN, self.config, lidar) & future_valid_BT
            collided_BT = collided_BT & ~gt_collided_BT
            self._states["gt_colliding_steps"] += gt_collided_BT.sum()
        scored_B = full_future_frames(future_valid_BT)
        full_BT = collided_BT[scored_B]
        self._states["collided_T"] += full_BT.sum(dim=0)
        self._states["any_upto_T"] += torch.cummax(full_BT.long(), dim=1).values.sum(dim=0)
        self._states["num_frames"] += scored_B.sum()
        self._states["collided_uniad_T"] += collided_BT.sum(dim=0)
        self._states["num_frames_uniad"] += collided_BT.shape[0]

    def compute(self) -> CollisionResult:
        s = self._reduced_states()
        n, n_uniad = int(s["num_frames"]), int(s["num_frames_uniad"])
        rate_T = s["collided_T"].double() / n * PERCENT if n else None
        any_T = s["any_upto_T"].double() / n * PERCENT if n else None
        uniad_T = s["collided_uniad_T"].double() / n_uniad * PERCENT if n_uniad else None

        def horizons(values_T, pick) -> HorizonValues | None:
            return None if values_T is None else HorizonValues.from_three(
                tuple(float(pick(values_T, k)) for k in HORIZON_WAYPOINTS))

        return CollisionResult(
            rate_mean_of_steps_upto_horizon_pct=horizons(rate_T, lambda v, k: v[:k].mean()),
            rate_at_horizon_pct=horizons(uniad_T, lambda v, k: v[k - 1]),
            rate_any_upto_horizon_pct=horizons(any_T, lambda v, k: v[k - 1]),
            rate_per_waypoint_pct=None if rate_T is None else tuple(float(v) for v in rate_T),
            num_frames=n,
            num_gt_colliding_steps=int(s["gt_colliding_steps"]),
            convention=self.config.convention,
            rate_per_waypoint_uniad_pct=None if uniad_T is None else tuple(float(v) for v in uniad_T),
            num_frames_uniad=n_uniad,
        )
