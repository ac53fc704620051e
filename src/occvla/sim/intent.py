"""The world's ground-truth intent: what the ego executes over [t, t + 3 s] after key frame t.

Read from the ego's step log (its manoeuvres and speed changes), never from the trajectory's
shape: a turn if the window holds the turn arc's midpoint, a lane change if it holds the
lane-boundary crossing, stop if the ego stands or crawls for most of the window; velocity is the
majority of the window's steps (accelerating / braking / neither).
"""

from __future__ import annotations

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.sim.ego import ACCEL_MPS2, DECEL_MPS2, StepLog

STOP_MIN_STEPS = 4  # "stop": at rest (or crawling) for at least 2 s of the 3 s window
TURN_JUDGED_BEFORE_END_STEPS = 0.5  # the last waypoint pair's direction is the heading at 2.75 s


def intent_at(log: list[StepLog], frame: int) -> MetaAction:
    """Ground-truth meta action of key frame `frame`: what the ego executes over the next 3 s."""
    window = log[frame : frame + FUTURE_STEPS]
    assert len(window) == FUTURE_STEPS, "simulate FUTURE_STEPS extra steps past the last frame"
    direction = DirectionAction.GO_STRAIGHT
    # A turn counts when the ego passes the arc's midpoint (half the 90 deg) before the middle of the
    # window's last interval — where the last waypoint pair's direction measures the heading.
    turns = [s.turn_mid for k, s in enumerate(window)
             if s.turn_mid is not None and k + s.turn_mid_frac <= FUTURE_STEPS - TURN_JUDGED_BEFORE_END_STEPS]
    crosses = [s.lane_cross for s in window if s.lane_cross is not None]
    if turns:
        direction = turns[0]
    elif crosses:
        direction = crosses[0]
    elif sum(s.stopped for s in window) >= STOP_MIN_STEPS:
        direction = DirectionAction.STOP
    # a step counts as accelerating / braking when its speed change is at least half a full step's
    # (the step in which the ego comes to rest is mostly spent standing)
    n_acc = sum(s.dv >= 0.5 * ACCEL_MPS2 * KEYFRAME_DT_S for s in window)
    n_dec = sum(s.dv <= -0.5 * DECEL_MPS2 * KEYFRAME_DT_S for s in window)
    n_keep = FUTURE_STEPS - n_acc - n_dec
    # Majority of the window's steps; a tie with "maintain" goes to the manoeuvre in progress.
    if n_acc > n_dec and n_acc >= n_keep:
        velocity = VelocityAction.ACCELERATE
    elif n_dec > n_acc and n_dec >= n_keep:
        velocity = VelocityAction.DECELERATE
    elif n_acc == n_dec and n_acc >= n_keep:
        net = sum(s.accel for s in window)
        velocity = VelocityAction.ACCELERATE if net > 0 else VelocityAction.DECELERATE
    else:
        velocity = VelocityAction.MAINTAIN_SPEED
    return MetaAction(velocity, direction)
