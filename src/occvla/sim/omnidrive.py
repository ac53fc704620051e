"""OmniDrive-nuScenes-style texts of a frame, from the world's ground truth: a scene description, VQA
pairs and a short conversation, in the files' own shapes (occvla/data/omnidrive.py reads them):

    desc: {"description": str, "action": str}
    vqa:  [{"question": str, "answer": str}, ...]
    conv: [{"question": str, "answer": str}, ...]

OmniDrive's texts are written by GPT-4o from the cameras and the planning information; these are
templates over the same facts (the agents the sensors saw, the ego's speed and its true intent over
the next 3 s), so `prepare --omnidrive` and a stage-1 run on them are tested end to end.
"""

from __future__ import annotations

import math
from collections import Counter

from occvla.core.meta_action import MetaAction
from occvla.sim.qa import PLURAL, RELATIONS, QAObject

NEAR_M = 20.0  # "nearby" in the VQA questions
BACK = "back"


def _bearing_word(obj: QAObject) -> str:
    """The object's direction from the ego, in the six camera sectors' words."""
    bearing = math.degrees(math.atan2(obj.y, obj.x))
    for name, lo, hi in RELATIONS:
        if lo < bearing <= hi:
            return name
    return BACK


def _count_phrase(name: str, n: int) -> str:
    return f"{n} {name if n == 1 else PLURAL[name]}"


def _action_text(intent: MetaAction) -> str:
    return f"You should {intent.velocity.text} and {intent.direction.text} over the next 3 seconds."


def frame_files(objects: list[QAObject], intent: MetaAction, speed_mps: float) -> dict[str, object]:
    """The three files' contents of one key frame: {"desc": ..., "vqa": [...], "conv": [...]}."""
    counts = Counter(o.name for o in objects)
    nearest = min(objects, key=lambda o: math.hypot(o.x, o.y), default=None)
    if counts:
        seen = ", ".join(_count_phrase(name, n) for name, n in sorted(counts.items()))
        scene = f"Around you there are {seen}."
    else:
        scene = "There are no other road users around you."
    if nearest is not None:
        scene += (f" The closest is a {nearest.name} about {math.hypot(nearest.x, nearest.y):.0f} m to the "
                  f"{_bearing_word(nearest)}.")
    description = f"You are driving at {speed_mps:.0f} m/s. {scene}"
    near = [o for o in objects if math.hypot(o.x, o.y) <= NEAR_M]
    vqa = [
        {"question": "What should you do next?",
         "answer": f"{_action_text(intent)} You are driving at {speed_mps:.0f} m/s."},
        {"question": f"Is anything within {NEAR_M:.0f} m of you?",
         "answer": (f"Yes: {', '.join(_count_phrase(n, c) for n, c in sorted(Counter(o.name for o in near).items()))}."
                    if near else "No, nothing is that close.")},
    ]
    conv = [
        {"question": "How many road users can you see?",
         "answer": f"I can see {len(objects)}." if objects else "I can see none."},
        {"question": "Which one is closest to you?",
         "answer": (f"A {nearest.name} to the {_bearing_word(nearest)}." if nearest is not None
                    else "There is no one around.")},
    ]
    return {"desc": {"description": description, "action": _action_text(intent)}, "vqa": vqa, "conv": conv}
