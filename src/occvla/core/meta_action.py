"""Meta actions: the discrete driving intent the VLM writes at the end of its chain of thought.

A meta action is velocity x direction (paper §3.3): 3 x 6 = 18 combinations. Its text form is the
last line of every CoT target, e.g. ``Meta action: decelerate, change lane left.``, and the
parser below reads it back from whatever a model generated.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass


class VelocityAction(enum.IntEnum):
    MAINTAIN_SPEED = 0
    ACCELERATE = 1
    DECELERATE = 2

    @property
    def text(self) -> str:
        return _VELOCITY_TEXT[self]


class DirectionAction(enum.IntEnum):
    GO_STRAIGHT = 0
    TURN_LEFT = 1
    TURN_RIGHT = 2
    CHANGE_LANE_LEFT = 3
    CHANGE_LANE_RIGHT = 4
    STOP = 5

    @property
    def text(self) -> str:
        return _DIRECTION_TEXT[self]


_VELOCITY_TEXT = {
    VelocityAction.MAINTAIN_SPEED: "maintain speed",
    VelocityAction.ACCELERATE: "accelerate",
    VelocityAction.DECELERATE: "decelerate",
}
_DIRECTION_TEXT = {
    DirectionAction.GO_STRAIGHT: "go straight",
    DirectionAction.TURN_LEFT: "turn left",
    DirectionAction.TURN_RIGHT: "turn right",
    DirectionAction.CHANGE_LANE_LEFT: "change lane left",
    DirectionAction.CHANGE_LANE_RIGHT: "change lane right",
    DirectionAction.STOP: "stop",
}
NUM_VELOCITY_ACTIONS = len(VelocityAction)
NUM_DIRECTION_ACTIONS = len(DirectionAction)

META_ACTION_PREFIX = "Meta action:"


@dataclass(frozen=True)
class MetaAction:
    velocity: VelocityAction
    direction: DirectionAction

    def to_text(self) -> str:
        """The CoT's final line; `parse_meta_action` inverts it exactly."""
        return f"{META_ACTION_PREFIX} {self.velocity.text}, {self.direction.text}."

    @property
    def joint_id(self) -> int:
        """Index in [0, 18): velocity-major."""
        return int(self.velocity) * NUM_DIRECTION_ACTIONS + int(self.direction)

    @classmethod
    def from_joint_id(cls, joint_id: int) -> MetaAction:
        if not 0 <= joint_id < NUM_VELOCITY_ACTIONS * NUM_DIRECTION_ACTIONS:
            raise ValueError(f"meta-action joint id {joint_id} is outside [0, 18)")
        v, d = divmod(joint_id, NUM_DIRECTION_ACTIONS)
        return cls(VelocityAction(v), DirectionAction(d))


# The fallback a planner uses when generated text has no readable meta action: keep lane and speed.
FALLBACK_META_ACTION = MetaAction(VelocityAction.MAINTAIN_SPEED, DirectionAction.GO_STRAIGHT)


@dataclass(frozen=True)
class ParsedMetaAction:
    action: MetaAction
    parsed: bool  # False: the text held no readable meta action and `action` is the fallback


# Longest phrases first so "change lane left" is never read as a shorter alternative.
def _alternation(phrases) -> str:
    return "|".join(r"\s+".join(map(re.escape, p.split())) for p in sorted(phrases, key=len, reverse=True))


_VEL_ALT = _alternation(_VELOCITY_TEXT.values())
_DIR_ALT = _alternation(_DIRECTION_TEXT.values())
_META_RE = re.compile(
    rf"meta\s+action\s*:\s*({_VEL_ALT})\s*,\s*({_DIR_ALT})\b",
    re.IGNORECASE,
)
_VEL_BY_TEXT = {t: v for v, t in _VELOCITY_TEXT.items()}
_DIR_BY_TEXT = {t: d for d, t in _DIRECTION_TEXT.items()}


def parse_meta_action(text: str) -> ParsedMetaAction:
    """Read the last ``Meta action: <velocity>, <direction>`` in `text`; never raises.

    Whitespace and case are forgiven; anything else unreadable yields the flagged fallback.
    """
    if not isinstance(text, str):
        return ParsedMetaAction(FALLBACK_META_ACTION, parsed=False)
    matches = list(_META_RE.finditer(text))
    if not matches:
        return ParsedMetaAction(FALLBACK_META_ACTION, parsed=False)
    last = matches[-1]
    velocity = _VEL_BY_TEXT[" ".join(last.group(1).lower().split())]
    direction = _DIR_BY_TEXT[" ".join(last.group(2).lower().split())]
    return ParsedMetaAction(MetaAction(velocity, direction), parsed=True)
