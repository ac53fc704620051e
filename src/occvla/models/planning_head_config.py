"""Configuration of the planning head (paper §3.4): an MLP from meta action, current velocity,
pooled visual tokens and (switchable, paper Table 5) ego history to 6 future waypoints."""

from __future__ import annotations

from dataclasses import dataclass

from occvla.config_validation import check_bool_fields, positive_int, positive_number
from occvla.constants import FUTURE_STEPS, HISTORY_STEPS


@dataclass(frozen=True)
class PlanningHeadConfig:
    visual_dim: int  # D of the pooled visual tokens (the VLM's text hidden size)
    hidden_dim: int = 256
    num_layers: int = 3  # Linear layers in the MLP, output layer included
    use_ego_history: bool = True
    num_waypoints: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    velocity_embed_dim: int = 16  # embedding of the meta action's velocity id
    direction_embed_dim: int = 16  # embedding of the meta action's direction id
    # Positions and speeds are divided by these before the MLP (and outputs multiplied back) so the
    # network sees O(1) numbers: nuScenes 3 s futures span ~0-40 m, speeds ~0-15 m/s.
    position_scale_m: float = 10.0
    velocity_scale_mps: float = 10.0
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
        check_bool_fields(self)  # use_ego_history, constant_velocity_prior
        for name in ("position_scale_m", "velocity_scale_mps"):
            positive_number(owner, name, getattr(self, name))
