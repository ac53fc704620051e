"""Configuration of the planning head (paper §3.4): an MLP from meta action, current velocity,
pooled visual tokens (switchable: `use_visual`, the head's own ablation) and (switchable, paper Table 5)
ego history to 6 future waypoints."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from occvla.config_validation import (
    check_bool_fields,
    fraction,
    positive_int,
    positive_number,
    require_enum,
)
from occvla.constants import FUTURE_STEPS, HISTORY_STEPS


class PlanningLoss(enum.Enum):
    """The waypoint regression loss (over the coordinates of valid waypoints, metres)."""

    L1 = "l1"  # mean absolute error (AD-MLP's loss); the default, see PlanningHeadConfig.loss
    MSE = "mse"  # mean squared error


@dataclass(frozen=True)
class PlanningHeadConfig:
    visual_dim: int  # D of the pooled visual tokens (the VLM's text hidden size)
    hidden_dim: int = 256
    num_layers: int = 3  # Linear layers in the MLP, output layer included
    use_ego_history: bool = True
    # The pooled visual vector as an input. False: the first layer has no columns for it and no
    # LayerNorm is built for it (a zeroed input would still leave its LayerNorm's bias feeding the
    # first layer, a learnable constant), so the head plans from the meta action and the ego state
    # alone: the control that shows whether the visual vector does any work (issue 24). A config.json
    # written before this field existed reads as True (`occvla.models.config_io.ADDED_FIELDS`).
    use_visual: bool = True
    num_waypoints: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    velocity_embed_dim: int = 16  # embedding of the meta action's velocity id
    direction_embed_dim: int = 16  # embedding of the meta action's direction id
    # Inputs are divided by these before the MLP so that the spread *between frames* of each ego
    # input is O(1) next to the 256+-wide layer-normed visual vector: 10 m/s and 10 m (the range of
    # the quantities) left the velocity/history inputs at ~0.1-0.3 across frames and the head
    # learned little from them in a short schedule (demo world, issue 13: ST-P3 L2 0.78 m at 10 / 10,
    # 0.65 m at 2.5 / 5 with acceleration at 0.5, over 5 seeds). Past step velocities from the
    # history share the velocity scale.
    position_scale_m: float = 5.0  # ego history positions (input) and the MLP's output offsets
    velocity_scale_mps: float = 2.5
    # Accelerations (finite differences of the step velocities the ego history gives; read only with
    # use_ego_history): AD-MLP's strongest ego-state input after the velocity.
    acceleration_scale_mps2: float = 0.5
    # Dropout on the layer-normed pooled visual vector while training. With ~100 training frames the
    # 256+ visual inputs let the MLP fit frames instead of motion (demo world: ridge regression on the
    # visual vector alone scored worse than constant velocity on val); 0.5 was best of 0 / 0.3 / 0.5 / 0.8.
    visual_dropout: float = 0.5
    # L1 rather than the squared error: frames whose speed is unknown (a scene's first key frame has
    # velocity 0 and no history) carry irreducible errors of 10-20 m that dominate a squared loss
    # (stage 3's per-batch MSE ranged 0.12-109); with L1 the demo head reached 0.65 m against 0.82 m.
    loss: PlanningLoss = PlanningLoss.L1
    # The MLP predicts the offset from the constant-velocity rollout (current velocity x t) instead of
    # absolute positions: an absolute-metre output starts as noise of ~position_scale_m at every
    # horizon, and a short schedule left it with a larger error at 1 s than at 3 s. With the prior the
    # untrained head is the kinematic baseline and training learns the correction (braking, turns).
    constant_velocity_prior: bool = True

    def __post_init__(self) -> None:
        owner = "PlanningHeadConfig"
        for name in (
            "visual_dim",
            "hidden_dim",
            "num_layers",
            "num_waypoints",
            "history_steps",
            "velocity_embed_dim",
            "direction_embed_dim",
        ):
            positive_int(owner, name, getattr(self, name))
        check_bool_fields(self)  # use_ego_history, use_visual, constant_velocity_prior
        for name in ("position_scale_m", "velocity_scale_mps", "acceleration_scale_mps2"):
            positive_number(owner, name, getattr(self, name))
        fraction(owner, "visual_dropout", self.visual_dropout)
        require_enum(owner, "loss", self.loss, PlanningLoss)
