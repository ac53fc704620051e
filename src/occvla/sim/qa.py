"""NuScenes-QA questions generated from a frame's annotation scene graph.

The scene graph of a frame is its annotated objects with at least one lidar point (what the
sensors saw), each with its NuScenes-QA class word, status word (from the nuScenes attribute) and
ego-frame position. Questions follow NuScenes-QA's five template types at hop 0 and hop 1 (hop 1
goes through a uniquely described reference object and a spatial relation); answers come from
the closed vocabulary. `parse_question` reads a generated question back into its `QuestionSpec`
so anyone can re-answer it from the annotations (`answer`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from occvla.core.nuscenes_qa_vocabulary import STATUS_BY_ATTRIBUTE, STATUSES, TEMPLATE_TYPES  # noqa: F401 (synth imports them here)
from occvla.sim.agents import ALL_CLASSES

OBJECT_NAMES: tuple[str, ...] = tuple(c.qa_name for c in ALL_CLASSES)
PLURAL = {name: (name + "es" if name.endswith("s") else name + "s") for name in OBJECT_NAMES}
MAX_COUNT_ANSWER = 10  # NuScenes-QA counts are "0".."10"
# Spatial relations of an object relative to a reference, by the bearing of (object - reference)
# in the ego frame, sectors matching the six camera directions (degrees, counter-clockwise).
RELATIONS = (("front", -30, 30), ("front left", 30, 90), ("back left", 90, 150), ("front right", -90, -30),
             ("back right", -150, -90))
BACK = "back"  # |bearing| > 150
QUESTIONS_PER_FRAME = 8
ATTEMPTS_PER_QUESTION = 6


@dataclass(frozen=True)
class QAObject:
    name: str  # NuScenes-QA class word
    status: str | None  # None for classes without attributes (barrier, traffic cone)
    x: float  # ego frame, metres
    y: float


@dataclass(frozen=True)
class QuestionSpec:
    template_type: str
    num_hop: int
    name: str | None = None  # object class (None: "thing")
    status: str | None = None
    name_b: str | None = None  # comparison: second class
    relation: str | None = None  # hop 1
    ref_name: str | None = None
    ref_status: str | None = None
    more: bool = False  # comparison: "more ... than" instead of "same number"


def relation_of(obj: QAObject, ref: QAObject) -> str:
    bearing = math.degrees(math.atan2(obj.y - ref.y, obj.x - ref.x))
    for name, lo, hi in RELATIONS:
        if lo < bearing <= hi:
            return name
    return BACK


def _matches(o: QAObject, name: str | None, status: str | None) -> bool:
    return (name is None or o.name == name) and (status is None or o.status == status)


def _pool(spec: QuestionSpec, objects: list[QAObject]) -> list[QAObject] | None:
    """Objects in scope: all (hop 0) or those in `relation` of the unique reference (hop 1)."""
    if spec.num_hop == 0:
        return list(objects)
    refs = [o for o in objects if _matches(o, spec.ref_name, spec.ref_status)]
    if len(refs) != 1:
        return None
    ref = refs[0]
    return [o for o in objects if o is not ref and relation_of(o, ref) == spec.relation]


def answer(spec: QuestionSpec, objects: list[QAObject]) -> str | None:
    """The answer in the closed vocabulary, or None when the question has no unique answer."""
    pool = _pool(spec, objects)
    if pool is None:
        return None
    selected = [o for o in pool if _matches(o, spec.name, spec.status)]
    if spec.template_type == "exist":
        return "yes" if selected else "no"
    if spec.template_type == "count":
        return str(len(selected)) if len(selected) <= MAX_COUNT_ANSWER else None
    if spec.template_type == "object":
        names = {o.name for o in selected}
        return names.pop() if len(names) == 1 else None
    if spec.template_type == "status":
        statuses = {o.status for o in selected}
        return statuses.pop() if len(statuses) == 1 and None not in statuses else None
    if spec.template_type == "comparison":
        n_a = len(selected)
        n_b = sum(_matches(o, spec.name_b, None) for o in pool)
        return ("yes" if n_a > n_b else "no") if spec.more else ("yes" if n_a == n_b else "no")
    raise ValueError(f"unknown template_type {spec.template_type!r}")


def _noun(name: str | None, status: str | None, plural: bool) -> str:
    word = "thing" if name is None else (PLURAL[name] if plural else name)
    if plural and name is None:
        word = "things"
    return f"{status} {word}" if status else word


def _ref_tail(spec: QuestionSpec) -> str:
    if spec.num_hop == 0:
        return ""
    return f" to the {spec.relation} of the {_noun(spec.ref_name, spec.ref_status, False)}"


def question_text(spec: QuestionSpec) -> str:
    tail = _ref_tail(spec)
    t = spec.template_type
    if t == "exist":
        return f"Are there any {_noun(spec.name, spec.status, True)}{tail}?"
    if t == "count":
        verb = "are" if spec.num_hop else "are there"
        return f"How many {_noun(spec.name, spec.status, True)} {verb}{tail}?"
    if t == "object":
        return f"What is the {_noun(None, spec.status, False)}{tail}?"
    if t == "status":
        return f"What is the status of the {_noun(spec.name, None, False)}{tail}?"
    if spec.more:
        return f"Are there more {_noun(spec.name, None, True)} than {_noun(spec.name_b, None, True)}{tail}?"
    return f"Are there the same number of {_noun(spec.name, None, True)} and {_noun(spec.name_b, None, True)}{tail}?"


# --- parsing back ------------------------------------------------------------------------------
_ALT = lambda words: "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))  # noqa: E731
_STATUS = f"(?:({_ALT(STATUSES)}) )?"
_SING = f"({_ALT(OBJECT_NAMES)})"
_PLUR = f"({_ALT(PLURAL.values())})"
_TAIL = f"(?: to the ({_ALT([r[0] for r in RELATIONS] + [BACK])}) of the {_STATUS}{_SING})?"
_PATTERNS = (
    ("exist", re.compile(rf"^Are there any {_STATUS}{_PLUR}{_TAIL}\?$")),
    ("count", re.compile(rf"^How many {_STATUS}{_PLUR} are(?: there)?{_TAIL}\?$")),
    ("object", re.compile(rf"^What is the {_STATUS}thing{_TAIL}\?$")),
    ("status", re.compile(rf"^What is the status of the {_SING}{_TAIL}\?$")),
    ("more", re.compile(rf"^Are there more {_PLUR} than {_PLUR}{_TAIL}\?$")),
    ("same", re.compile(rf"^Are there the same number of {_PLUR} and {_PLUR}{_TAIL}\?$")),
)
_SINGULAR = {v: k for k, v in PLURAL.items()}


def parse_question(text: str) -> QuestionSpec:
    for kind, pattern in _PATTERNS:
        m = pattern.match(text)
        if not m:
            continue
        g = m.groups()
        rel, ref_status, ref_name = g[-3], g[-2], g[-1]
        hop = 0 if rel is None else 1
        common = {"num_hop": hop, "relation": rel, "ref_name": ref_name, "ref_status": ref_status}
        if kind in ("exist", "count"):
            return QuestionSpec(kind, name=_SINGULAR[g[1]], status=g[0], **common)
        if kind == "object":
            return QuestionSpec(kind, status=g[0], **common)
        if kind == "status":
            return QuestionSpec(kind, name=g[0], **common)
        return QuestionSpec("comparison", name=_SINGULAR[g[0]], name_b=_SINGULAR[g[1]], more=kind == "more", **common)
    raise ValueError(f"not a synthetic NuScenes-QA question: {text!r}")


# --- generation ----------------------------------------------------------------------------------
def generate_questions(rng: np.random.Generator, objects: list[QAObject]) -> list[tuple[QuestionSpec, str]]:
    """Up to QUESTIONS_PER_FRAME distinct (spec, answer) pairs, covering types and hops in turn."""
    combos = [(t, h) for t in TEMPLATE_TYPES for h in (0, 1)]
    order = rng.permutation(len(combos))
    out: list[tuple[QuestionSpec, str]] = []
    seen: set[str] = set()
    for idx in order:
        if len(out) >= QUESTIONS_PER_FRAME:
            break
        t, hop = combos[int(idx)]
        for _ in range(ATTEMPTS_PER_QUESTION):
            spec = _sample_spec(rng, t, hop, objects)
            if spec is None:
                continue
            ans = answer(spec, objects)
            text = question_text(spec)
            if ans is not None and text not in seen:
                seen.add(text)
                out.append((spec, ans))
                break
    return out


def _sample_spec(rng: np.random.Generator, t: str, hop: int, objects: list[QAObject]) -> QuestionSpec | None:
    def pick(seq):
        return seq[int(rng.integers(len(seq)))] if seq else None

    present = sorted({o.name for o in objects})
    # half the time ask about a class that is present, else any class (answers "no" / "0")
    name = pick(present) if present and rng.random() < 0.6 else pick(OBJECT_NAMES)
    rel = ref_name = ref_status = None
    if hop == 1:
        described = {}
        for o in objects:
            described.setdefault((o.name, o.status), []).append(o)
        unique = sorted(k for k, v in described.items() if len(v) == 1)
        key = pick(unique)
        if key is None:
            return None
        ref_name, ref_status = key
        rel = pick([r[0] for r in RELATIONS] + [BACK])
    statuses = sorted({o.status for o in objects if o.name == name and o.status is not None})
    status = pick(statuses) if statuses and rng.random() < 0.5 else None
    common = {"num_hop": hop, "relation": rel, "ref_name": ref_name, "ref_status": ref_status}
    if t in ("exist", "count"):
        return QuestionSpec(t, name=name, status=status, **common)
    if t == "object":
        all_status = sorted({o.status for o in objects if o.status is not None})
        s = pick(all_status)
        return None if s is None else QuestionSpec(t, status=s, **common)
    if t == "status":
        with_status = sorted({o.name for o in objects if o.status is not None})
        n = pick(with_status)
        return None if n is None else QuestionSpec(t, name=n, **common)
    name_b = pick([n for n in OBJECT_NAMES if n != name])
    return QuestionSpec("comparison", name=name, name_b=name_b, more=bool(rng.random() < 0.5), **common)
