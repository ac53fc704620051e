"""The checks every reply gets (the privileged-state validation AutoVLA and OmniDrive use): a chain
that fails one is kept with the reasons in its `flags`, never dropped and never trained on unreviewed
(`occvla.data.annotated_cot.choose_chains`).

Checks, each a flag when it fails:
  - the chain parses with `occvla.data.cot.parse_cot`, unchanged (after `normalise_chain`);
  - its Meta action line is the ground truth's, its History line the past action's;
  - every object the description or the Scene line names at a distance ("car 12 m") matches an
    annotated object of that class whose distance is within `distance_tolerance_m(d)`
    (max(2 m, 20 % of d): nuScenes-style distances read off images are rough at range);
  - no annotated object within `AHEAD_RADIUS_M` ahead (the three forward sectors, visible enough to
    describe by CoTConfig's rule) is left out of both.
"""

from __future__ import annotations

import math
import re

from occvla.annotate.prompts import past_words
from occvla.core.meta_action import MetaAction
from occvla.data.cot import (
    HISTORY_PREFIX,
    OBJECT_CLASSES,
    CoTConfig,
    CoTParseError,
    history_line,
    parse_cot,
    region_of,
)
from occvla.data.frame_types import ObjectBox

AHEAD_RADIUS_M = 10.0
AHEAD_REGIONS = ("ahead", "ahead left", "ahead right")
MIN_TOLERANCE_M, RELATIVE_TOLERANCE = 2.0, 0.2
REFUSAL_OPENINGS = ("i'm sorry", "i am sorry", "sorry,", "i can't", "i cannot", "i am unable", "i'm unable",
                    "i won't", "as an ai")

_CLASS_WORDS = {c.replace("_", " "): c for c in OBJECT_CLASSES}
# plurals too ("2 cars 10 m"): the description is free text
_MENTION_RE = re.compile(
    r"\b(" + "|".join(sorted((re.escape(w) for w in _CLASS_WORDS), key=len, reverse=True)) + r")(?:e?s)?\b"
    r"[^.;\n\d]{0,24}?(\d+(?:\.\d+)?)\s*(?:m|metres|meters)\b", re.IGNORECASE)


def distance_tolerance_m(distance_m: float) -> float:
    return max(MIN_TOLERANCE_M, RELATIVE_TOLERANCE * distance_m)


def normalise_chain(text: str) -> str:
    """The reply with code fences, blank lines and surrounding spaces removed (nothing else changed)."""
    lines = [line.strip() for line in text.strip().split("\n")]
    return "\n".join(line for line in lines if line and not line.startswith("```"))


def refusal_of(text: str, refusal: str | None, finish_reason: str | None) -> str | None:
    """Why a reply is a refusal, or None."""
    if refusal:
        return f"refusal: {' '.join(refusal.split())[:120]}"
    if finish_reason == "content_filter":
        return "refusal: the endpoint's content filter stopped the reply"
    if text.strip().lower().startswith(REFUSAL_OPENINGS):
        return f"refusal: {' '.join(text.split())[:120]}"
    return None


def mentions_in(text: str) -> list[tuple[str, float]]:
    """(class, metres) of every "<class> ... <n> m" in free text."""
    return [(_CLASS_WORDS[m.group(1).lower()], float(m.group(2))) for m in _MENTION_RE.finditer(text)]


def _distance(box: ObjectBox) -> float:
    return math.hypot(box.center_xyz[0], box.center_xyz[1])


def _matches(category: str, distance: float, box: ObjectBox) -> bool:
    return box.detection_name == category and abs(_distance(box) - distance) <= distance_tolerance_m(distance)


def check_chain(chain: str, description: str, action: MetaAction, past: MetaAction | None,
                objects: tuple[ObjectBox, ...], config: CoTConfig | None = None) -> tuple[str, ...]:
    """The flags of one frame's reply (empty: every check passed); `config`: the CoT's (default CoTConfig())."""
    config = CoTConfig() if config is None else config
    flags: list[str] = []
    try:
        cot = parse_cot(chain)
    except CoTParseError as exc:
        flags.append(f"unparseable chain: {exc}")
        cot = None
    if cot is not None:
        if cot.action != action:
            flags.append(f"meta action: the chain says {cot.action.to_text()!r}, the ground truth is {action.to_text()!r}")
        if cot.history != past:
            flags.append(f"history: the chain says {history_line(chain)!r}, the past action is "
                         f"{HISTORY_PREFIX} {past_words(past)}.")
    named = mentions_in(description)
    if cot is not None:
        named += [(m.category, float(m.distance_m)) for m in cot.scene]
    for category, distance in sorted(set(named)):
        if not any(_matches(category, distance, box) for box in objects):
            flags.append(f"not in the annotations: {category.replace('_', ' ')} {distance:g} m "
                         f"(no annotated {category} within {distance_tolerance_m(distance):g} m of that distance)")
    for box in objects:
        if box.detection_name not in OBJECT_CLASSES:
            continue
        if box.visibility != 0 and box.visibility < config.min_visibility:
            continue  # hidden in the images: the LLM cannot be asked to see it
        x, y = box.center_xyz[0], box.center_xyz[1]
        if _distance(box) > AHEAD_RADIUS_M or region_of(x, y) not in AHEAD_REGIONS:
            continue
        if not any(_matches(category, distance, box) for category, distance in named):
            flags.append(f"left out: the annotated {box.detection_name.replace('_', ' ')} {_distance(box):.0f} m "
                         f"{region_of(x, y)} (within {AHEAD_RADIUS_M:g} m ahead) is not described")
    return tuple(flags)
