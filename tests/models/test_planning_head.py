"""Planning head: shapes, the ego-history switch and its padding flags, the kinematics it reads from
the history, the masked waypoint losses, visual dropout, and that it can learn."""

import math

import pytest
import torch

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import NUM_DIRECTION_ACTIONS, NUM_VELOCITY_ACTIONS
from occvla.models.planning_head import (
    PlanningHead,
    PlanningHeadConfig,
    PlanningLoss,
    ego_input_width,
    waypoint_l1,
    waypoint_mse,
)

PALIGEMMA2_3B_HIDDEN = 2304


def _inputs(b: int, visual_dim: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    return dict(
        meta_velocity_B=torch.randint(0, NUM_VELOCITY_ACTIONS, (b,), generator=gen),
        meta_direction_B=torch.randint(0, NUM_DIRECTION_ACTIONS, (b,), generator=gen),
        velocity_B2=10 * torch.rand(b, 2, generator=gen),
        visual_BD=torch.randn(b, visual_dim, generator=gen),
    )


def test_shapes_and_full_size_parameter_count():
    head = PlanningHead(PlanningHeadConfig(visual_dim=PALIGEMMA2_3B_HIDDEN))
    print(
        f"\nfull planning head (D={PALIGEMMA2_3B_HIDDEN}): {sum(p.numel() for p in head.parameters()):,} parameters"
    )
    history = torch.randn(3, HISTORY_STEPS, 2)
    out = head(**_inputs(3, PALIGEMMA2_3B_HIDDEN), ego_history_BH2=history, history_valid_BH=_all_valid(3))
    assert out.shape == (3, FUTURE_STEPS, 2) and out.dtype == torch.float32
    # The first layer reads the meta-action embeddings, velocity, visual features, per history step
    # its position and validity flag, and per history interval a step velocity and an acceleration.
    cfg = head.config
    kinematics = 2 * (HISTORY_STEPS - 1) * 2
    expected = cfg.velocity_embed_dim + cfg.direction_embed_dim + 2 + cfg.visual_dim + HISTORY_STEPS * 3 + kinematics
    assert head.mlp[0].in_features == expected == cfg.velocity_embed_dim + cfg.direction_embed_dim + cfg.visual_dim \
        + ego_input_width(cfg)
    off = PlanningHead(PlanningHeadConfig(visual_dim=PALIGEMMA2_3B_HIDDEN, use_ego_history=False))
    assert off.mlp[0].in_features == cfg.velocity_embed_dim + cfg.direction_embed_dim + 2 + cfg.visual_dim


def _all_valid(b: int) -> torch.Tensor:
    return torch.ones(b, HISTORY_STEPS, dtype=torch.bool)


def test_output_ignores_ego_history_when_switched_off():
    torch.manual_seed(0)
    off = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False)).eval()  # no visual dropout
    inputs = _inputs(4, 16)
    base = off(**inputs)
    assert torch.equal(off(**inputs, ego_history_BH2=torch.randn(4, HISTORY_STEPS, 2)), base)
    padded = torch.zeros(4, HISTORY_STEPS, dtype=torch.bool)
    assert torch.equal(off(**inputs, ego_history_BH2=1e3 * torch.randn(4, HISTORY_STEPS, 2),
                           history_valid_BH=padded), base)
    torch.manual_seed(0)
    on = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=True)).eval()
    h1, h2 = torch.randn(4, HISTORY_STEPS, 2), torch.randn(4, HISTORY_STEPS, 2)
    valid = _all_valid(4)
    assert not torch.allclose(on(**inputs, ego_history_BH2=h1, history_valid_BH=valid),
                              on(**inputs, ego_history_BH2=h2, history_valid_BH=valid))
    with pytest.raises(ValueError, match="use_ego_history=True needs ego_history"):
        on(**inputs)
    with pytest.raises(ValueError, match="needs history_valid_BH, bool"):
        on(**inputs, ego_history_BH2=h1)


def test_padded_history_is_flagged_not_read_as_a_standing_car():
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=True)).eval()
    inputs = _inputs(2, 16)
    # A scene's second key frame: one real past step, three padded ones (oldest first).
    valid = torch.tensor([[False, False, False, True]] * 2)
    real = torch.tensor([[[0.0, 0.0]] * 3 + [[-4.0, 0.0]]] * 2)
    plan = head(**inputs, ego_history_BH2=real, history_valid_BH=valid)
    # Whatever the padding holds, the head sees zeros there: the plan does not change.
    garbage = real.clone()
    garbage[:, :3] = 1e3 * torch.randn(2, 3, 2)
    assert torch.equal(head(**inputs, ego_history_BH2=garbage, history_valid_BH=valid), plan)
    # A car that truly stood at the origin for 2 s (every step valid, positions 0) is another input.
    standing = head(**inputs, ego_history_BH2=torch.zeros(2, HISTORY_STEPS, 2), history_valid_BH=_all_valid(2))
    no_history = head(**inputs, ego_history_BH2=torch.zeros(2, HISTORY_STEPS, 2),
                      history_valid_BH=torch.zeros(2, HISTORY_STEPS, dtype=torch.bool))
    assert not torch.allclose(standing, no_history)


def _constant_acceleration_history(b: int, v0: float, a: float) -> tuple[torch.Tensor, torch.Tensor]:
    """History positions (oldest first) and current velocity of a car moving along x with speed
    v0 + a t (t = 0 now), as the data's backward differences see it."""
    times_H = -KEYFRAME_DT_S * torch.arange(HISTORY_STEPS, 0, -1, dtype=torch.float32)  # -2.0 .. -0.5 s
    x_H = v0 * times_H + 0.5 * a * times_H**2
    history = torch.zeros(b, HISTORY_STEPS, 2)
    history[..., 0] = x_H
    velocity = torch.zeros(b, 2)
    velocity[:, 0] = -x_H[-1] / KEYFRAME_DT_S  # backward difference over the last interval
    return history, velocity


def test_kinematics_read_from_the_history_are_finite_differences():
    cfg = PlanningHeadConfig(visual_dim=8)
    head = PlanningHead(cfg)
    history, velocity = _constant_acceleration_history(1, v0=8.0, a=-1.5)
    ego = head._ego_inputs(velocity, history, _all_valid(1))[0]
    assert ego.shape == (ego_input_width(cfg),)
    h = HISTORY_STEPS
    step_velocities = ego[2 + 3 * h : 2 + 3 * h + 2 * (h - 1)].view(h - 1, 2) * cfg.velocity_scale_mps
    accelerations = ego[2 + 3 * h + 2 * (h - 1) :].view(h - 1, 2) * cfg.acceleration_scale_mps2
    # Step velocities rise by a x dt per interval; every backward-difference acceleration is a.
    assert torch.allclose(step_velocities[1:, 0] - step_velocities[:-1, 0], torch.full((h - 2,), -1.5 * KEYFRAME_DT_S))
    assert torch.allclose(accelerations[:, 0], torch.full((h - 1,), -1.5), atol=1e-5)
    assert torch.equal(accelerations[:, 1], torch.zeros(h - 1))
    # At a scene's second key frame (one real past step) no acceleration is known: all read 0, and
    # whatever the padding holds does not reach them.
    valid = torch.tensor([[False, False, False, True]])
    garbage = history.clone()
    garbage[:, :3] = float("nan")
    ego = head._ego_inputs(velocity, garbage, valid)[0]
    assert torch.isfinite(ego).all() and torch.equal(ego[2 + 3 * h :], torch.zeros(4 * (h - 1)))


def test_visual_dropout_acts_in_training_only():
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False, visual_dropout=0.5))
    inputs = _inputs(4, 16)
    head.eval()
    assert torch.equal(head(**inputs), head(**inputs))
    head.train()
    assert not torch.equal(head(**inputs), head(**inputs))
    none = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False, visual_dropout=0.0)).train()
    assert torch.equal(none(**inputs), none(**inputs))


def test_meta_action_changes_the_plan():
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False)).eval()
    inputs = _inputs(2, 16)
    other = dict(inputs, meta_direction_B=(inputs["meta_direction_B"] + 1) % NUM_DIRECTION_ACTIONS)
    assert not torch.allclose(head(**inputs), head(**other))


def test_waypoint_mse_hand_case_skips_invalid_waypoints():
    pred = torch.zeros(1, 3, 2, requires_grad=True)
    target = torch.tensor([[[1.0, 2.0], [3.0, 0.0], [float("nan"), float("nan")]]])
    valid = torch.tensor([[True, True, False]])
    loss = waypoint_mse(pred, target, valid)
    assert loss.item() == pytest.approx((1 + 4 + 9 + 0) / 4)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and torch.equal(pred.grad[0, 2], torch.zeros(2))
    none_valid = waypoint_mse(pred, target, torch.zeros_like(valid))
    assert none_valid.item() == 0.0


def test_waypoint_l1_hand_case_and_the_configured_loss():
    pred = torch.zeros(1, 3, 2, requires_grad=True)
    target = torch.tensor([[[1.0, -2.0], [3.0, 0.0], [float("nan"), float("nan")]]])
    valid = torch.tensor([[True, True, False]])
    loss = waypoint_l1(pred, target, valid)
    assert loss.item() == pytest.approx((1 + 2 + 3 + 0) / 4)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and torch.equal(pred.grad[0, 2], torch.zeros(2))
    assert waypoint_l1(pred, target, torch.zeros_like(valid)).item() == 0.0
    for kind, expected in ((PlanningLoss.L1, waypoint_l1), (PlanningLoss.MSE, waypoint_mse)):
        head = PlanningHead(PlanningHeadConfig(visual_dim=8, loss=kind))
        assert head.loss(pred, target, valid).item() == pytest.approx(expected(pred, target, valid).item())
    with pytest.raises(ValueError, match="PlanningHeadConfig.loss must be a PlanningLoss"):
        PlanningHeadConfig(visual_dim=8, loss="huber")


def _train_losses(head: PlanningHead, target_of, steps: int = 200) -> list[float]:
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    valid = torch.ones(64, FUTURE_STEPS, dtype=torch.bool)
    losses = []
    for step in range(steps):
        inputs = _inputs(64, 8, seed=step)
        target = target_of(inputs)
        loss = head.loss(head(**inputs), target, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


TIMES_1T1 = KEYFRAME_DT_S * torch.arange(1, FUTURE_STEPS + 1).view(1, -1, 1)


def test_head_learns_constant_velocity_rollout_without_the_prior():
    # Target: keep the current velocity for 6 steps of 0.5 s; without the prior the MLP must learn it
    # from velocity_B2 alone.
    torch.manual_seed(0)
    head = PlanningHead(
        PlanningHeadConfig(visual_dim=8, hidden_dim=64, use_ego_history=False, constant_velocity_prior=False)
    )
    losses = _train_losses(head, lambda inputs: inputs["velocity_B2"].unsqueeze(1) * TIMES_1T1)
    assert math.isfinite(losses[-1])
    assert sum(losses[-10:]) / 10 < 0.05 * sum(losses[:10]) / 10


def test_untrained_head_with_prior_is_the_constant_velocity_rollout():
    torch.manual_seed(0)
    inputs = _inputs(5, 16)
    rollout_BT2 = inputs["velocity_B2"].unsqueeze(1) * TIMES_1T1
    head = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False)).eval()
    out_BT2 = head(**inputs)
    # Within centimetres of v x t (the small-gain output layer), yet not exactly it (inputs still act).
    assert (out_BT2 - rollout_BT2).abs().max() < 0.1
    assert not torch.equal(out_BT2, rollout_BT2)
    # Without the prior the untrained output is metres away from the rollout at 3 s.
    torch.manual_seed(0)
    plain = PlanningHead(PlanningHeadConfig(visual_dim=16, use_ego_history=False, constant_velocity_prior=False))
    assert (plain(**inputs) - rollout_BT2)[:, -1].norm(dim=-1).mean() > 1.0


def test_head_with_prior_learns_a_braking_correction():
    # Target: a constant deceleration of 2 m/s^2 from the current velocity; the prior alone is off by
    # a t^2 = 9 m at 3 s, so the head must learn the offset.
    decel_mps2 = 2.0
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=8, hidden_dim=64, use_ego_history=False))

    def braking(inputs):
        v_B12 = inputs["velocity_B2"].unsqueeze(1)
        direction_B12 = v_B12 / v_B12.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return v_B12 * TIMES_1T1 - 0.5 * decel_mps2 * TIMES_1T1**2 * direction_B12

    losses = _train_losses(head, braking)
    assert math.isfinite(losses[-1])
    # The default loss is L1 (metres, not m^2): it falls from 1.9 m to 0.14 m on this seed.
    assert head.config.loss is PlanningLoss.L1
    assert sum(losses[-10:]) / 10 < 0.1 * sum(losses[:10]) / 10
