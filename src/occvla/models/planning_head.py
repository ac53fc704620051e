"""Planning head (paper §3.4): MLP over the meta action, current velocity, pooled visual tokens
(switchable: `PlanningHeadConfig.use_visual`) and (switchable, paper Table 5) ego history -> future
waypoints, by default as the offset from the constant-velocity rollout (see
`PlanningHeadConfig.constant_velocity_prior`).

With `use_visual` off the head keeps its interface (`visual_BD` is still given, and its shape checked:
it fixes the batch) but builds no parameter that reads it: no LayerNorm for it, no first-layer columns.

Shape legend: B batch; D pooled visual feature width; H history steps (4); T future waypoints (6);
2 = (x forward, y left) in the current ego frame, metres (velocity: m/s).

Ego inputs (each divided by its scale in the config): the current velocity always; with the ego
history on, also the H history positions, H validity flags, and the history's kinematics: the H - 1
step velocities between consecutive history positions and the H - 1 accelerations between consecutive
step velocities (the last one against the current velocity: the data's backward-difference
acceleration, `occvla.data.trajectory`). The kinematics are a fixed reparametrisation of the history,
read only when it is: with the history off the head sees the current velocity alone. Measured on the
demo world (issue 13), positions alone left the head at 0.85 m ST-P3 L2, with the kinematics 0.65 m.

History near a scene's start is padded: the head reads the padded positions as 0 whatever the data
holds, a step velocity or acceleration as 0 unless both its ends are real, and the H validity flags
beside them, so a padded step never reads as "the car stood there" (a real standing car has valid
flags). The flags are UniAD's past-trajectory mask, as an input.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from occvla.constants import KEYFRAME_DT_S
from occvla.core.meta_action import NUM_DIRECTION_ACTIONS, NUM_VELOCITY_ACTIONS
from occvla.models.planning_head_config import PlanningHeadConfig, PlanningLoss

__all__ = ["PlanningHead", "PlanningHeadConfig", "PlanningLoss", "ego_input_width", "visual_input_width", "waypoint_l1",
           "waypoint_mse"]

XY = 2  # planar coordinates per waypoint / velocity
# With the constant-velocity prior the output layer starts this small (not zero, so every input
# still moves the plan): the untrained head is then the kinematic rollout within centimetres.
RESIDUAL_INIT_GAIN = 0.01


def ego_input_width(config: PlanningHeadConfig) -> int:
    """Ego numbers the first layer reads: the velocity, and with the history its positions, flags,
    step velocities and accelerations."""
    if not config.use_ego_history:
        return XY
    h = config.history_steps
    return XY + h * XY + h + 2 * (h - 1) * XY


def visual_input_width(config: PlanningHeadConfig) -> int:
    """Visual numbers the first layer reads: the pooled vector's D, or none with `use_visual` off."""
    return config.visual_dim if config.use_visual else 0


class PlanningHead(nn.Module):
    def __init__(self, config: PlanningHeadConfig):
        super().__init__()
        self.config = config
        self.velocity_embed = nn.Embedding(NUM_VELOCITY_ACTIONS, config.velocity_embed_dim)
        self.direction_embed = nn.Embedding(NUM_DIRECTION_ACTIONS, config.direction_embed_dim)
        # VLM hidden states have arbitrary scale per channel; normalise before mixing with metres.
        # Without the visual input neither is built: the state dict then has no visual_norm.* keys.
        if config.use_visual:
            self.visual_norm = nn.LayerNorm(config.visual_dim)
            self.visual_dropout = nn.Dropout(config.visual_dropout)
        in_dim = config.velocity_embed_dim + config.direction_embed_dim + visual_input_width(config) \
            + ego_input_width(config)
        layers: list[nn.Module] = []
        for _ in range(config.num_layers - 1):
            layers += [nn.Linear(in_dim, config.hidden_dim), nn.GELU()]
            in_dim = config.hidden_dim
        out_layer = nn.Linear(in_dim, config.num_waypoints * XY)
        if config.constant_velocity_prior:
            with torch.no_grad():
                out_layer.weight.mul_(RESIDUAL_INIT_GAIN)
                out_layer.bias.zero_()
        layers.append(out_layer)
        self.mlp = nn.Sequential(*layers)
        # Waypoint times t = dt, 2 dt, ... (s): the constant-velocity rollout is velocity x t.
        times_T = KEYFRAME_DT_S * torch.arange(1, config.num_waypoints + 1, dtype=torch.float32)
        self.register_buffer("times_T", times_T, persistent=False)

    def forward(
        self,
        meta_velocity_B: torch.Tensor,
        meta_direction_B: torch.Tensor,
        velocity_B2: torch.Tensor,
        visual_BD: torch.Tensor,
        ego_history_BH2: torch.Tensor | None = None,
        history_valid_BH: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """-> waypoints (B, T, 2), metres, current ego frame: with `constant_velocity_prior` the
        rollout velocity x t plus the MLP's offset, else the MLP's output alone.

        With `use_ego_history` off the history and its flags are not read at all (they may be None),
        so the output cannot depend on them; with it on, both are required (bool flags, False = padding).
        With `use_visual` off `visual_BD`'s values are not read either (only its shape is checked).
        """
        cfg = self.config
        b = visual_BD.shape[0]
        if visual_BD.shape != (b, cfg.visual_dim):
            raise ValueError(
                f"PlanningHead: visual_BD must be (B, {cfg.visual_dim}), got {tuple(visual_BD.shape)}"
            )
        for name, t, shape in (
            ("meta_velocity_B", meta_velocity_B, (b,)),
            ("meta_direction_B", meta_direction_B, (b,)),
            ("velocity_B2", velocity_B2, (b, XY)),
        ):
            if t.shape != shape:
                raise ValueError(f"PlanningHead: {name} must have shape {shape}, got {tuple(t.shape)}")
        dtype = visual_BD.dtype
        parts = [
            self.velocity_embed(meta_velocity_B.long()).to(dtype),
            self.direction_embed(meta_direction_B.long()).to(dtype),
            *([self.visual_dropout(self.visual_norm(visual_BD))] if cfg.use_visual else []),
            self._ego_inputs(velocity_B2, ego_history_BH2, history_valid_BH).to(dtype),
        ]
        out_BK = self.mlp(torch.cat(parts, dim=-1))
        waypoints_BT2 = out_BK.reshape(b, cfg.num_waypoints, XY) * cfg.position_scale_m
        if cfg.constant_velocity_prior:
            times_T = self.times_T.to(dtype)
            waypoints_BT2 = waypoints_BT2 + velocity_B2.to(dtype)[:, None, :] * times_T[None, :, None]
        return waypoints_BT2

    def _ego_inputs(
        self,
        velocity_B2: torch.Tensor,
        ego_history_BH2: torch.Tensor | None,
        history_valid_BH: torch.Tensor | None,
    ) -> torch.Tensor:
        """(B, ego_input_width) float32, each input divided by its scale (module docstring)."""
        cfg = self.config
        velocity_B2 = velocity_B2.float()
        if not cfg.use_ego_history:
            return velocity_B2 / cfg.velocity_scale_mps
        b = velocity_B2.shape[0]
        if ego_history_BH2 is None or ego_history_BH2.shape != (b, cfg.history_steps, XY):
            got = None if ego_history_BH2 is None else tuple(ego_history_BH2.shape)
            raise ValueError(
                f"PlanningHead: use_ego_history=True needs ego_history_BH2 of shape "
                f"({b}, {cfg.history_steps}, {XY}), got {got}"
            )
        if history_valid_BH is None or history_valid_BH.shape != (b, cfg.history_steps) \
                or history_valid_BH.dtype != torch.bool:
            got = None if history_valid_BH is None else (tuple(history_valid_BH.shape), history_valid_BH.dtype)
            raise ValueError(
                f"PlanningHead: use_ego_history=True needs history_valid_BH, bool of shape "
                f"({b}, {cfg.history_steps}), got {got}"
            )
        valid_BH = history_valid_BH
        # where() before any arithmetic: padding (even NaN) reaches neither the inputs nor the gradient.
        history_BH2 = torch.where(valid_BH[..., None], ego_history_BH2.float(), 0.0)
        step_valid_BK = valid_BH[:, 1:] & valid_BH[:, :-1]  # K = H - 1 intervals
        step_velocity_BK2 = torch.where(
            step_valid_BK[..., None], (history_BH2[:, 1:] - history_BH2[:, :-1]) / KEYFRAME_DT_S, 0.0
        )
        # The current velocity closes the sequence: valid iff the last history step is real.
        velocity_BH2 = torch.cat([step_velocity_BK2, velocity_B2[:, None]], dim=1)
        velocity_valid_BH = torch.cat([step_valid_BK, valid_BH[:, -1:]], dim=1)
        accel_valid_BK = velocity_valid_BH[:, 1:] & velocity_valid_BH[:, :-1]
        accel_BK2 = torch.where(
            accel_valid_BK[..., None], (velocity_BH2[:, 1:] - velocity_BH2[:, :-1]) / KEYFRAME_DT_S, 0.0
        )
        return torch.cat([
            velocity_B2 / cfg.velocity_scale_mps,
            (history_BH2 / cfg.position_scale_m).reshape(b, -1),
            valid_BH.float(),
            (step_velocity_BK2 / cfg.velocity_scale_mps).reshape(b, -1),
            (accel_BK2 / cfg.acceleration_scale_mps2).reshape(b, -1),
        ], dim=-1)

    def loss(self, pred_BT2: torch.Tensor, target_BT2: torch.Tensor, valid_BT: torch.Tensor) -> torch.Tensor:
        """The configured waypoint loss (`PlanningHeadConfig.loss`) over valid waypoints."""
        if self.config.loss is PlanningLoss.L1:
            return waypoint_l1(pred_BT2, target_BT2, valid_BT)
        return waypoint_mse(pred_BT2, target_BT2, valid_BT)


def waypoint_mse(pred_BT2: torch.Tensor, target_BT2: torch.Tensor, valid_BT: torch.Tensor) -> torch.Tensor:
    """Mean squared error in m^2 over the coordinates of valid waypoints (x and y each count once).

    Invalid waypoints (scene ended) contribute nothing; no valid waypoint gives 0, no host sync.
    """
    return _masked_mean(pred_BT2, target_BT2, valid_BT, "waypoint_mse", lambda d: d.pow(2))


def waypoint_l1(pred_BT2: torch.Tensor, target_BT2: torch.Tensor, valid_BT: torch.Tensor) -> torch.Tensor:
    """Mean absolute error in m over the coordinates of valid waypoints (x and y each count once);
    invalid waypoints contribute nothing, no valid waypoint gives 0, as `waypoint_mse`."""
    return _masked_mean(pred_BT2, target_BT2, valid_BT, "waypoint_l1", torch.abs)


def _masked_mean(pred_BT2: torch.Tensor, target_BT2: torch.Tensor, valid_BT: torch.Tensor, name: str,
                 elementwise: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    if pred_BT2.shape != target_BT2.shape or valid_BT.shape != pred_BT2.shape[:-1]:
        raise ValueError(
            f"{name}: pred {tuple(pred_BT2.shape)}, target {tuple(target_BT2.shape)} and valid "
            f"{tuple(valid_BT.shape)} must be (B, T, 2), (B, T, 2), (B, T)"
        )
    valid_BT1 = valid_BT.unsqueeze(-1).bool()
    # Mask the difference with where() before squaring (or abs): a NaN target at an invalid waypoint
    # then reaches neither the sum nor (through the backward) the gradient.
    diff_BT2 = torch.where(valid_BT1, pred_BT2.float() - target_BT2.float(), 0.0)
    denom = valid_BT1.sum().to(torch.float32) * pred_BT2.shape[-1]
    return elementwise(diff_BT2).sum() / torch.where(denom > 0, denom, torch.ones_like(denom))
