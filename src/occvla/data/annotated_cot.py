"""Annotated chains of thought: the records `occvla annotate` writes, the decisions `occvla review`
writes, and the rule that picks the chain training reads (`prepare --cot-from`).

The paper's CoT text is written by a vision LLM and refined by a person. Three files carry that:

- the annotations, one JSON object per line (`AnnotationRecord`), appended as frames finish; a frame
  annotated twice keeps its last line (a re-run after an edit of the prompts replaces, never mixes);
- the review decisions, one small JSON file per frame in `<annotations>.review/<sample_token>.json`
  (`ReviewDecision`), each replaced atomically. A decision carries a revision number: a save names
  the revision it was made from and is refused when the file has moved on since (two tabs on one
  frame: the second save says so instead of silently overwriting the first);
- the prepared split, whose summary records where each chain came from.

This module is on the data floor so that prepare can read both files; the annotation client and the
review app sit above it and share these types.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.data.errors import DataFormatError
from occvla.data.safe_names import check_name

ANNOTATION_FORMAT_VERSION = 1
DECISION_FORMAT_VERSION = 1
DECISIONS = ("accepted", "edited", "rejected")


@dataclass(frozen=True)
class AnnotationRecord:
    """One key frame's LLM-written chain and everything needed to judge and reproduce it."""

    sample_token: str
    scene_name: str
    split: str  # the prepared split's name ("train", "val", ...)
    model: str  # the model name sent to the endpoint
    prompt_version: str  # the versioned prompt files' version (provenance of the text)
    image_size: int  # longer side, in pixels, of each of the six views sent
    description: str  # call 1's scene description
    chain: str  # call 2's chain, in occvla.data.cot's layout (History / Reasoning / Meta action lines)
    meta_action: str  # the ground truth's MetaAction.to_text() the chain was asked to reach
    past_meta_action: str  # the past action's text, or cot.UNKNOWN_PAST_TEXT
    flags: tuple[str, ...] = ()  # reasons the checks failed; empty: every check passed
    llm_direction: str | None = None  # --llm-direction's reply (a DirectionAction name), else None
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cache_keys: tuple[str, ...] = ()  # content addresses of the requests behind this record
    format_version: int = ANNOTATION_FORMAT_VERSION

    @property
    def flagged(self) -> bool:
        return bool(self.flags)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


@dataclass(frozen=True)
class ReviewDecision:
    """A person's verdict on one frame's chain. `chain` is the text to train on ("" when rejected)."""

    sample_token: str
    decision: str  # one of DECISIONS
    chain: str
    revision: int  # 1 for the first decision on the frame, +1 for each later one
    decided_at: float = field(default_factory=time.time)  # Unix seconds
    note: str = ""
    format_version: int = DECISION_FORMAT_VERSION


class StaleDecisionError(DataFormatError):
    """A save was made from a revision that is no longer the current one (another tab saved first)."""

    def __init__(self, sample_token: str, based_on: int, current: int):
        super().__init__(f"{sample_token}: this edit was made from revision {based_on}, but revision "
                         f"{current} has been saved since (another tab or reviewer); reload the frame "
                         "and decide again")
        self.sample_token = sample_token
        self.based_on = based_on
        self.current = current


def _fields(cls) -> set[str]:
    return set(cls.__dataclass_fields__)


def _record_from(obj: object, where: str) -> AnnotationRecord:
    if not isinstance(obj, dict):
        raise DataFormatError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    missing = sorted(f for f in ("sample_token", "scene_name", "split", "model", "prompt_version",
                                 "image_size", "description", "chain", "meta_action", "past_meta_action")
                     if f not in obj)
    if missing:
        raise DataFormatError(f"{where}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(obj) - _fields(AnnotationRecord))
    if unknown:
        raise DataFormatError(f"{where}: unknown field(s) {', '.join(unknown)}")
    version = obj.get("format_version", ANNOTATION_FORMAT_VERSION)
    if version != ANNOTATION_FORMAT_VERSION:
        raise DataFormatError(f"{where}: format_version {version!r}; this reader knows "
                              f"{ANNOTATION_FORMAT_VERSION}")
    for name in ("sample_token", "scene_name", "split", "model", "prompt_version", "description", "chain",
                 "meta_action", "past_meta_action"):
        if not isinstance(obj[name], str):
            raise DataFormatError(f"{where}: field {name} must be a string, got {obj[name]!r}")
    check_name(obj["sample_token"], f"{where}: sample_token")
    for name in ("image_size", "prompt_tokens", "completion_tokens"):
        value = obj.get(name, 0)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise DataFormatError(f"{where}: field {name} must be a non-negative int, got {value!r}")
    for name in ("flags", "cache_keys"):
        value = obj.get(name, [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise DataFormatError(f"{where}: field {name} must be a list of strings, got {value!r}")
    direction = obj.get("llm_direction")
    if direction is not None and not isinstance(direction, str):
        raise DataFormatError(f"{where}: field llm_direction must be a string or null, got {direction!r}")
    return AnnotationRecord(**{**obj, "flags": tuple(obj.get("flags", ())),
                               "cache_keys": tuple(obj.get("cache_keys", ()))})


def read_annotations(path: Path) -> dict[str, AnnotationRecord]:
    """Every frame's last record in the JSONL file `path`. A torn last line (a writer killed mid-line)
    is ignored, as the writer's own resume ignores it; a malformed line elsewhere is an error naming
    the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: no annotations file")
    records: dict[str, AnnotationRecord] = {}
    # Bytes split first, each line decoded alone: a bad byte is named by its line, and a last line torn
    # inside a multi-byte character is a torn line like any other.
    lines = path.read_bytes().split(b"\n")
    for number, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        where = f"{path}:{number}"
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            if number == len(lines):  # no newline after it: the writer died while writing it
                break
            why = (f"not UTF-8 ({err.reason} at byte {err.start})" if isinstance(err, UnicodeDecodeError)
                   else f"not JSON ({err.msg})")
            raise DataFormatError(f"{where}: {why}") from None
        record = _record_from(obj, where)
        records[record.sample_token] = record
    return records


def decisions_dir(annotations: Path) -> Path:
    """Where the review decisions of the annotations file `annotations` live."""
    annotations = Path(annotations)
    return annotations.with_name(annotations.name + ".review")


def _decision_from(obj: object, where: str) -> ReviewDecision:
    if not isinstance(obj, dict):
        raise DataFormatError(f"{where}: expected a JSON object")
    unknown = sorted(set(obj) - _fields(ReviewDecision))
    missing = sorted({"sample_token", "decision", "chain", "revision"} - set(obj))
    if unknown or missing:
        raise DataFormatError(f"{where}: unknown field(s) {unknown}, missing field(s) {missing}")
    if obj["decision"] not in DECISIONS:
        raise DataFormatError(f"{where}: decision {obj['decision']!r} is not one of {', '.join(DECISIONS)}")
    revision = obj["revision"]
    if not isinstance(revision, int) or isinstance(revision, bool) or revision < 1:
        raise DataFormatError(f"{where}: revision must be an int >= 1, got {revision!r}")
    if not isinstance(obj["chain"], str) or not isinstance(obj.get("note", ""), str):
        raise DataFormatError(f"{where}: chain and note must be strings")
    if obj.get("format_version", DECISION_FORMAT_VERSION) != DECISION_FORMAT_VERSION:
        raise DataFormatError(f"{where}: format_version {obj.get('format_version')!r}; this reader knows "
                              f"{DECISION_FORMAT_VERSION}")
    return ReviewDecision(**obj)


def _decision_path(folder: Path, sample_token: str) -> Path:
    return Path(folder) / f"{check_name(sample_token, 'sample token')}.json"


def read_decision(folder: Path, sample_token: str) -> ReviewDecision | None:
    path = _decision_path(folder, sample_token)
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise DataFormatError(f"{path}: not UTF-8 ({err.reason} at byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise DataFormatError(f"{path}: not JSON ({err.msg})") from None
    decision = _decision_from(obj, str(path))
    if decision.sample_token != sample_token:
        raise DataFormatError(f"{path}: holds sample_token {decision.sample_token!r}, not {sample_token!r}")
    return decision


def read_decisions(folder: Path) -> dict[str, ReviewDecision]:
    """Every decision in `folder` (none when it does not exist), by sample token."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    out = {}
    for path in sorted(folder.glob("*.json")):
        if path.name.startswith("."):
            continue  # a writer's temporary file
        decision = read_decision(folder, path.stem)
        if decision is not None:
            out[decision.sample_token] = decision
    return out


@contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def save_decision(folder: Path, sample_token: str, decision: str, chain: str, based_on_revision: int,
                  note: str = "") -> ReviewDecision:
    """Write a decision made from revision `based_on_revision` (0: the frame had none) as the next
    revision, atomically. Raises StaleDecisionError when another save got there first."""
    if decision not in DECISIONS:
        raise ValueError(f"decision must be one of {', '.join(DECISIONS)}, got {decision!r}")
    if decision == "rejected":
        chain = ""
    with _folder_lock(Path(folder)):
        current = read_decision(folder, sample_token)
        current_revision = current.revision if current is not None else 0
        if current_revision != based_on_revision:
            raise StaleDecisionError(sample_token, based_on_revision, current_revision)
        saved = ReviewDecision(sample_token=sample_token, decision=decision, chain=chain,
                               revision=current_revision + 1, note=note)
        write_text_atomic(_decision_path(folder, sample_token), json.dumps(asdict(saved), sort_keys=True) + "\n",
                          fsync=True)
    return saved


@dataclass(frozen=True)
class ChosenChain:
    """The chain training reads for one frame, and why."""

    chain: str
    source: str  # "llm" (unflagged), "reviewed-accepted", "reviewed-edited"


def choose_chains(annotations: Mapping[str, AnnotationRecord],
                  decisions: Mapping[str, ReviewDecision]) -> tuple[dict[str, ChosenChain], dict[str, str]]:
    """(chosen chains by sample token, excluded frames by sample token -> reason).

    A reviewed frame follows its decision (accepted: the LLM's chain; edited: the person's; rejected:
    excluded). An unreviewed frame is used when every check passed and excluded when it is flagged:
    a flagged chain is never trained on unless a person accepted or edited it."""
    chosen: dict[str, ChosenChain] = {}
    excluded: dict[str, str] = {}
    for token, record in annotations.items():
        decision = decisions.get(token)
        if decision is not None:
            if decision.decision == "rejected":
                excluded[token] = "rejected in review"
            elif decision.decision == "edited":
                chosen[token] = ChosenChain(decision.chain, "reviewed-edited")
            else:
                chosen[token] = ChosenChain(record.chain, "reviewed-accepted")
        elif record.flagged:
            excluded[token] = "flagged (" + "; ".join(record.flags) + "), not reviewed"
        else:
            chosen[token] = ChosenChain(record.chain, "llm")
    return chosen, excluded
