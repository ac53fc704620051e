"""The planning head's kinematics on a partial history (a frame near a scene's start): which step
velocities and accelerations are real comes from the validity flags of both their ends, and the last
acceleration (against the current velocity) is real iff the newest history step is.

Hand case: a car along x whose history positions are known exactly, so every expected input is a
number written out here, not re-derived by the code under test."""

import pytest
import torch

from occvla.constants import HISTORY_STEPS, KEYFRAME_DT_S
from occvla.models.planning_head import PlanningHead, PlanningHeadConfig

H = HISTORY_STEPS  # 4 past steps, oldest first, at -2.0, -1.5, -1.0, -0.5 s
DT = KEYFRAME_DT_S
# Positions (x, metres) of a braking car at -2.0 .. -0.5 s, and its current (backward-difference) speed.
X_H = (-20.0, -14.0, -9.0, -4.5)
V_NOW = 9.5  # m/s; the last step's velocity is (-4.5 - -9.0) / 0.5 = 9.0, so the last acceleration is 1.0 m/s^2
STEP_V = tuple((b - a) / DT for a, b in zip(X_H[:-1], X_H[1:], strict=True))  # 12.0, 10.0, 9.0 m/s


def _kinematics(cfg: PlanningHeadConfig, first_valid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(step velocities (H-1,), accelerations (H-1,)) along x, in m/s and m/s^2, that the head reads
    when the history's steps before `first_valid` are padding (their positions are garbage)."""
    head = PlanningHead(cfg)
    valid_1H = torch.tensor([[i >= first_valid for i in range(H)]])
    history_1H2 = torch.zeros(1, H, 2)
    history_1H2[0, :, 0] = torch.tensor(X_H)
    history_1H2[0, :first_valid] = float("nan")  # padding must reach no input
    velocity_12 = torch.tensor([[V_NOW, 0.0]])
    ego = head._ego_inputs(velocity_12, history_1H2, valid_1H)[0]
    assert torch.isfinite(ego).all()
    start = 2 + 3 * H  # after the velocity, the positions and the flags
    step_v = ego[start : start + 2 * (H - 1)].view(H - 1, 2)
    accel = ego[start + 2 * (H - 1) :].view(H - 1, 2)
    assert torch.equal(step_v[:, 1], torch.zeros(H - 1)) and torch.equal(accel[:, 1], torch.zeros(H - 1))
    return step_v[:, 0], accel[:, 0]


@pytest.mark.parametrize("first_valid", range(H))
def test_partial_history_kinematics_are_real_only_where_both_ends_are(first_valid):
    cfg = PlanningHeadConfig(visual_dim=8, velocity_scale_mps=2.0, acceleration_scale_mps2=0.5)
    step_v, accel = _kinematics(cfg, first_valid)
    # Step velocity k spans history steps k and k + 1: real iff k >= first_valid.
    expected_v = [STEP_V[k] / cfg.velocity_scale_mps if k >= first_valid else 0.0 for k in range(H - 1)]
    assert step_v.tolist() == pytest.approx(expected_v)
    # Acceleration k is velocity k + 1 minus velocity k, where velocity H - 1 is the current velocity:
    # the current velocity is real because the *newest* history step is (it is at every first_valid
    # here); so the last acceleration is real whenever the last step velocity is.
    velocities = [*STEP_V, V_NOW]
    expected_a = [(velocities[k + 1] - velocities[k]) / DT / cfg.acceleration_scale_mps2
                  if k >= first_valid else 0.0 for k in range(H - 1)]
    assert accel.tolist() == pytest.approx(expected_a)
    if first_valid < H - 1:
        # The last acceleration in particular: (v_now - v_last_step) / dt / scale = (9.5 - 9) / 0.5 / 0.5.
        assert accel[-1].item() == pytest.approx((V_NOW - STEP_V[-1]) / DT / cfg.acceleration_scale_mps2) == 2.0
    else:
        # One real past step: no step velocity, so no acceleration either.
        assert accel[-1].item() == 0.0


def test_a_fully_padded_history_reads_no_kinematics():
    cfg = PlanningHeadConfig(visual_dim=8)
    step_v, accel = _kinematics(cfg, first_valid=H)
    assert torch.equal(step_v, torch.zeros(H - 1)) and torch.equal(accel, torch.zeros(H - 1))
