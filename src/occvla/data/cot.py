"""Chain-of-thought text: built from the annotations, parsed back exactly.

Fixed structure, one part per line (the paper's order: scene description, history, reasoning, action):

    Scene: car 12 m ahead (moving); pedestrian 8 m ahead right (standing).
    History: maintain speed, go straight.
    Reasoning: a car 12 m ahead (moving) in the ego lane, so the ego vehicle will decelerate and go straight.
    Meta action: decelerate, go straight.

The scene lists the relevant objects (nuScenes detection classes within a radius of the ego, nearest
first) with their distance in whole metres, their bearing sector in the ego frame and their state
(from the annotation attributes). History is the past meta action, labelled from the ego history
only, so nothing in the prompt or history leaks the future; at a scene's first key frames, with too
little past to label (`labeller.MIN_PAST_STEPS_FOR_PAST_ACTION`), prompt and history say "unknown"
(`History: unknown.`) rather than invent one. The reasoning names the causes of the action (`Cause`:
today the nearest visible object in the ego lane ahead — a lead vehicle, a pedestrian crossing, a
static blocker — read from the annotations alone, so real nuScenes frames get the same text; and,
where the source knows them, the traffic control ahead: a light and its state, a stop sign, a lower
limit sign, which a version-2 synthetic world passes in (`control_causes.py`; nuScenes annotates no
lights) and ties the action to them; "the ego lane is clear" only when there is no cause. The last line is
`MetaAction.to_text()`. `format_cot(parse_cot(text)) == text` for every text `format_cot` writes.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import Enum

from occvla.config_validation import int_in_range, positive_int, positive_number
from occvla.core.meta_action import (
    META_ACTION_PREFIX,
    DirectionAction,
    MetaAction,
    VelocityAction,
)
from occvla.core.nuscenes_qa_vocabulary import STATUS_BY_ATTRIBUTE, STATUSES
from occvla.data.errors import DataFormatError
from occvla.data.frame_types import ObjectBox

# nuScenes detection classes, written with spaces in text.
OBJECT_CLASSES: tuple[str, ...] = (
    "car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle",
    "bicycle", "traffic_cone", "barrier",
)
# Eight 45-degree bearing sectors, counter-clockwise from straight ahead (ego x axis; y is left).
REGIONS: tuple[str, ...] = (
    "ahead", "ahead left", "left", "behind left", "behind", "behind right", "right", "ahead right",
)
SECTOR_RAD = 2 * math.pi / len(REGIONS)
# Object states are NuScenes-QA's status words.
ATTRIBUTE_STATES = STATUS_BY_ATTRIBUTE
STATES = STATUSES

SCENE_PREFIX = "Scene:"
HISTORY_PREFIX = "History:"
REASONING_PREFIX = "Reasoning:"
NO_OBJECTS_TEXT = "no relevant objects nearby"
CLEAR_TEXT = "the ego lane is clear"
CAUSE_SEPARATOR = " and "  # between the causes of one reasoning line (no mention holds it)
UNKNOWN_PAST_TEXT = "unknown"  # the past meta action of a frame without enough history
ACTION_LINK = "so the ego vehicle will"

COT_PROMPT = "Past meta action: {past}. Describe the scene and predict the ego vehicle's meta action."
DESCRIPTION_PROMPT = "Describe the objects around the ego vehicle."


class CoTParseError(DataFormatError):
    """The text does not have the CoT structure `format_cot` writes."""


@dataclass(frozen=True)
class CoTConfig:
    scene_radius_m: float = 30.0  # objects farther than this are not described
    max_objects: int = 6  # nearest first; bounds the target length
    # The ego lane, for the reasoning's lead object: an object whose box reaches within this of the
    # ego's centreline (|y| of its centre minus half its lateral extent), which is the simulated
    # world's lane-blocking half-width (sim/agents.py LANE_HALF_CORRIDOR_M).
    lane_half_width_m: float = 1.6
    lookahead_m: float = 40.0  # how far ahead the ego lane is searched (the rendered range)
    # nuScenes visibility level (1: 0-40 %, 2: 40-60 %, ...) an object needs to be described: the
    # model sees only the images, so describing a hidden object would teach it to hallucinate.
    # Objects of unknown visibility (0) are described.
    min_visibility: int = 2

    def __post_init__(self) -> None:
        for name in ("scene_radius_m", "lane_half_width_m", "lookahead_m"):
            positive_number("CoTConfig", name, getattr(self, name))
        int_in_range("CoTConfig", "min_visibility", self.min_visibility, 1, 4)  # nuScenes' levels 1-4
        positive_int("CoTConfig", "max_objects", self.max_objects)


@dataclass(frozen=True)
class ObjectMention:
    category: str  # one of OBJECT_CLASSES
    distance_m: int
    region: str  # one of REGIONS
    state: str | None  # one of STATES or None

    def to_text(self) -> str:
        text = f"{self.category.replace('_', ' ')} {self.distance_m} m {self.region}"
        return f"{text} ({self.state})" if self.state is not None else text


LIGHT_STATES: tuple[str, ...] = ("green", "amber", "red", "red-amber")


@dataclass(frozen=True)
class ControlMention:
    """Traffic control the images show ahead on the ego's road (not an annotated object: nuScenes has no
    light states; a source that knows them passes them to `build_cot`, as the synthetic world does)."""

    distance_m: int
    state: str | None = None  # a light's, one of LIGHT_STATES
    limit_kmh: int | None = None  # a speed-limit sign's


class CauseKind(Enum):
    """What a cause of the action is; the value is its sentence: `{subject}` an object mention,
    `{state}` / `{distance}` / `{limit}` a control mention's fields. A new kind is a member here and a
    rule where its source is read; format and parse follow from the template."""

    IN_EGO_LANE = "{article} {subject} in the ego lane"  # the lead: any object in the ego lane ahead
    TRAFFIC_LIGHT = "{article} {state} light {distance} m ahead"
    STOP_SIGN = "a stop sign {distance} m ahead"
    SPEED_LIMIT = "a {limit} km/h limit sign {distance} m ahead"


@dataclass(frozen=True)
class Cause:
    """One reason the reasoning line gives for the action."""

    kind: CauseKind
    subject: ObjectMention | ControlMention

    def __post_init__(self) -> None:
        wants = ObjectMention if self.kind == CauseKind.IN_EGO_LANE else ControlMention
        if not isinstance(self.subject, wants):
            raise TypeError(f"a {self.kind.name} cause names a {wants.__name__}, got {self.subject!r}")
        if self.kind == CauseKind.TRAFFIC_LIGHT and self.subject.state not in LIGHT_STATES:
            raise ValueError(f"a light's state is one of {LIGHT_STATES}, got {self.subject.state!r}")
        if self.kind == CauseKind.SPEED_LIMIT and self.subject.limit_kmh is None:
            raise ValueError("a speed-limit cause needs limit_kmh")

    def to_text(self) -> str:
        s = self.subject
        if isinstance(s, ObjectMention):
            return self.kind.value.format(article=_article(s.category), subject=s.to_text())
        article = _article(s.state) if s.state is not None else ""  # only a light's template has one
        return self.kind.value.format(article=article, state=s.state, distance=s.distance_m, limit=s.limit_kmh)


@dataclass(frozen=True)
class CoT:
    scene: tuple[ObjectMention, ...]
    history: MetaAction | None  # the past meta action; None: unknown (too little history)
    causes: tuple[Cause, ...]  # what the action answers to; () when the ego lane is clear
    action: MetaAction


def _article(category: str) -> str:
    return "an" if category[0] in "aeiou" else "a"


def region_of(x: float, y: float) -> str:
    sector = int(math.floor((math.atan2(y, x) + SECTOR_RAD / 2) / SECTOR_RAD)) % len(REGIONS)
    return REGIONS[sector]


def mention_of(box: ObjectBox) -> ObjectMention:
    x, y = box.center_xyz[0], box.center_xyz[1]
    state = next((ATTRIBUTE_STATES[a] for a in box.attributes if a in ATTRIBUTE_STATES), None)
    return ObjectMention(box.detection_name, int(round(math.hypot(x, y))), region_of(x, y), state)


def _visible(boxes: list[ObjectBox], config: CoTConfig) -> list[ObjectBox]:
    return [b for b in boxes if b.visibility == 0 or b.visibility >= config.min_visibility]


def scene_mentions(boxes: list[ObjectBox], config: CoTConfig) -> tuple[ObjectMention, ...]:
    """The scene line's objects (also the description target; needs no meta action)."""
    relevant = [
        b for b in _visible(boxes, config)
        if b.detection_name in OBJECT_CLASSES and math.hypot(b.center_xyz[0], b.center_xyz[1]) <= config.scene_radius_m
    ]
    # Distance then class then position: a total order, so the text is deterministic.
    relevant.sort(key=lambda b: (math.hypot(b.center_xyz[0], b.center_xyz[1]), b.detection_name, b.center_xyz))
    return tuple(mention_of(b) for b in relevant[: config.max_objects])


def _lateral_half_extent(box: ObjectBox) -> float:
    """Half the box's extent across the ego's heading: half its width when it drives the ego's way,
    half its length when it crosses."""
    length, width = box.size_lwh[0], box.size_lwh[1]
    return abs(length / 2 * math.sin(box.yaw)) + abs(width / 2 * math.cos(box.yaw))


def in_ego_lane(box: ObjectBox, config: CoTConfig) -> bool:
    """Ahead of the ego (0 < x <= lookahead) with its box reaching into the ego lane: |y| of its
    centre within `lane_half_width_m` plus its lateral half extent. Needs only the annotation (the
    ego-frame box), so real nuScenes frames are read the same way; the ego frame's y = 0 is the ego's
    own path, which is the lane it drives in."""
    x, y = box.center_xyz[0], box.center_xyz[1]
    return 0.0 < x <= config.lookahead_m and abs(y) <= config.lane_half_width_m + _lateral_half_extent(box)


def find_causes(boxes: list[ObjectBox], config: CoTConfig) -> tuple[Cause, ...]:
    """The causes of the action that the annotations show (boxes already visibility-filtered): the
    nearest object in the ego lane ahead, which the ego follows or stops for."""
    in_lane = [b for b in boxes if b.detection_name in OBJECT_CLASSES and in_ego_lane(b, config)]
    lead = min(in_lane, key=lambda b: (b.center_xyz[0], b.detection_name, b.center_xyz), default=None)
    return () if lead is None else (Cause(CauseKind.IN_EGO_LANE, mention_of(lead)),)


def build_cot(boxes: list[ObjectBox], history: MetaAction | None, action: MetaAction, config: CoTConfig,
              controls: tuple[Cause, ...] = ()) -> CoT:
    """`controls`: the traffic-control causes the source knows (lights, stop signs, limits), named
    before the lead object."""
    boxes = _visible(boxes, config)
    return CoT(scene=scene_mentions(boxes, config), history=history, causes=controls + find_causes(boxes, config),
               action=action)


def _action_words(action: MetaAction) -> str:
    return f"{action.velocity.text}, {action.direction.text}"


def _past_words(past: MetaAction | None) -> str:
    return UNKNOWN_PAST_TEXT if past is None else _action_words(past)


def format_scene(scene: tuple[ObjectMention, ...]) -> str:
    body = "; ".join(m.to_text() for m in scene) if scene else NO_OBJECTS_TEXT
    return f"{SCENE_PREFIX} {body}."


def format_cot(cot: CoT) -> str:
    situation = CAUSE_SEPARATOR.join(c.to_text() for c in cot.causes) if cot.causes else CLEAR_TEXT
    reasoning = (
        f"{REASONING_PREFIX} {situation}, {ACTION_LINK} {cot.action.velocity.text} and {cot.action.direction.text}."
    )
    return "\n".join(
        [format_scene(cot.scene), f"{HISTORY_PREFIX} {_past_words(cot.history)}.", reasoning, cot.action.to_text()]
    )


def cot_prompt(past: MetaAction | None) -> str:
    return COT_PROMPT.format(past=_past_words(past))


# --- parsing ---------------------------------------------------------------------------------

def _alt(words) -> str:
    return "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))


_CLASS_TEXT = {c.replace("_", " "): c for c in OBJECT_CLASSES}
_MENTION = rf"({_alt(_CLASS_TEXT)}) (\d+) m ({_alt(REGIONS)})(?: \(({_alt(STATES)})\))?"
_MENTION_RE = re.compile(_MENTION)
_VEL = {v.text: v for v in VelocityAction}
_DIR = {d.text: d for d in DirectionAction}
_ACTION = rf"({_alt(_VEL)}), ({_alt(_DIR)})"
_HISTORY_RE = re.compile(rf"{re.escape(HISTORY_PREFIX)} (?:{_ACTION}|{re.escape(UNKNOWN_PAST_TEXT)})\.")
_REASONING_RE = re.compile(
    rf"{re.escape(REASONING_PREFIX)} (.+), {re.escape(ACTION_LINK)} ({_alt(_VEL)}) and ({_alt(_DIR)})\."
)


_PLACEHOLDERS = {"{article}": "an?", "{subject}": _MENTION, "{state}": f"({_alt(LIGHT_STATES)})",
                 "{distance}": r"(\d+)", "{limit}": r"(\d+)"}


def _cause_pattern(kind: CauseKind) -> re.Pattern:
    text = re.escape(kind.value)
    for placeholder, pattern in _PLACEHOLDERS.items():
        text = text.replace(re.escape(placeholder), pattern)
    return re.compile(text)


_CAUSE_RES = {kind: _cause_pattern(kind) for kind in CauseKind}
_FINAL_RE = re.compile(rf"{re.escape(META_ACTION_PREFIX)} {_ACTION}\.")


def _mention(groups) -> ObjectMention:
    category, distance, region, state = groups
    return ObjectMention(_CLASS_TEXT[category], int(distance), region, state)


def _parse_cause(text: str) -> Cause:
    for kind, pattern in _CAUSE_RES.items():
        match = pattern.fullmatch(text)
        if match is None:
            continue
        g = match.groups()
        if kind == CauseKind.IN_EGO_LANE:
            return Cause(kind, _mention(g))
        if kind == CauseKind.TRAFFIC_LIGHT:
            return Cause(kind, ControlMention(int(g[1]), state=g[0]))
        if kind == CauseKind.SPEED_LIMIT:
            return Cause(kind, ControlMention(int(g[1]), limit_kmh=int(g[0])))
        return Cause(kind, ControlMention(int(g[0])))
    raise CoTParseError(f"reasoning cause {text!r} is not one of {[k.value for k in CauseKind]}")


def parse_scene(line: str) -> tuple[ObjectMention, ...]:
    prefix = f"{SCENE_PREFIX} "
    if not line.startswith(prefix) or not line.endswith("."):
        raise CoTParseError(f"scene line must read '{SCENE_PREFIX} ... .', got {line!r}")
    body = line[len(prefix) : -1]
    if body == NO_OBJECTS_TEXT:
        return ()
    mentions = []
    for item in body.split("; "):
        match = _MENTION_RE.fullmatch(item)
        if match is None:
            raise CoTParseError(f"scene item {item!r} is not '<class> <metres> m <region> [(<state>)]'")
        mentions.append(_mention(match.groups()))
    return tuple(mentions)


def parse_cot(text: str) -> CoT:
    """Read every part of a CoT text back; raises CoTParseError naming the part that is malformed.
    For generated text whose only need is the action, use `meta_action.parse_meta_action`."""
    lines = text.split("\n")
    if len(lines) != 4:
        raise CoTParseError(f"CoT must have 4 lines (scene, history, reasoning, meta action), got {len(lines)}")
    scene = parse_scene(lines[0])
    history = _HISTORY_RE.fullmatch(lines[1])
    if history is None:
        raise CoTParseError(f"history line must read '{HISTORY_PREFIX} <velocity>, <direction>.' or "
                            f"'{HISTORY_PREFIX} {UNKNOWN_PAST_TEXT}.', got {lines[1]!r}")
    reasoning = _REASONING_RE.fullmatch(lines[2])
    if reasoning is None:
        raise CoTParseError(f"reasoning line is malformed: {lines[2]!r}")
    final = _FINAL_RE.fullmatch(lines[3])
    if final is None:
        raise CoTParseError(f"final line must read '{META_ACTION_PREFIX} <velocity>, <direction>.', got {lines[3]!r}")
    action = MetaAction(_VEL[final.group(1)], _DIR[final.group(2)])
    reasoned = MetaAction(_VEL[reasoning.group(2)], _DIR[reasoning.group(3)])
    if reasoned != action:
        raise CoTParseError(f"reasoning concludes {reasoned.to_text()!r} but the final line is {lines[3]!r}")
    situation = reasoning.group(1)
    causes = () if situation == CLEAR_TEXT else tuple(_parse_cause(t) for t in situation.split(CAUSE_SEPARATOR))
    return CoT(
        scene=scene,
        history=None if history.group(1) is None else MetaAction(_VEL[history.group(1)], _DIR[history.group(2)]),
        causes=causes,
        action=action,
    )


def action_spans(text: str) -> tuple[tuple[int, int], ...]:
    """(start, end) character spans of a CoT's History and Meta action lines: the words that follow
    from what the model is given, by copying (the History line is the prompt's past action; the Meta
    action line repeats the reasoning's conclusion). What `cot_action_loss_weight` weighs: ~12 of a CoT's
    ~80 target tokens, which under the plain token mean a small model learns as their class prior
    instead of reading the prompt and its own reasoning (configs/pretrain/README.md). The reasoning's
    own conclusion is not weighted: weighting the decision too (a guess from the scene, not a copy)
    taught no copy in 200 steps where the two lines alone had taught one."""
    spans, start = [], 0
    for line in text.split("\n"):
        if line.startswith((HISTORY_PREFIX, META_ACTION_PREFIX)):
            spans.append((start, start + len(line)))
        start += len(line) + 1
    return tuple(spans)


def history_line(text: str) -> str | None:
    """The History line of a chain of thought (stripped), None where it has none: what a generated CoT
    is compared on for copying the prompt's past action."""
    for line in text.splitlines():
        if line.startswith(HISTORY_PREFIX):
            return line.strip()
    return None
