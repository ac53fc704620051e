"""Configuration of the planning head (paper §3.4): an MLP from meta action, current velocity,
pooled visual tokens and (switchable, paper Table 5) ego history to 6 future waypoints."""

from __future__ import annotations

from dataclasses import dataclass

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

    def __post_init__(self) -> None:
        for name in (
            "visual_dim",
            "hidden_dim",
            "num_layers",
            "num_waypoints",
            "history_steps",
            "velocity_embed_dim",
            "direction_embed_dim",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"PlanningHeadConfig.{name} must be a positive int, got {value!r}")
        if not isinstance(self.use_ego_history, bool):
            raise ValueError(
                f"PlanningHeadConfig.use_ego_history must be True or False, got {self.use_ego_history!r}"
            )
        for name in ("position_scale_m", "velocity_scale_mps"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or value <= 0:
                raise ValueError(f"PlanningHeadConfig.{name} must be a positive number, got {value!r}")
