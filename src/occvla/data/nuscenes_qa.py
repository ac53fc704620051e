"""NuScenes-QA question files: ``NuScenes_{train,val}_questions.json`` holding
``{"info": ..., "questions": [{"split", "sample_token", "question", "answer", "num_hop",
"template_type"}, ...]}``. Answers come from a closed vocabulary; accuracy is exact match.

What the official files bring: count answers are JSON numbers (``"answer": 2``) and the official
loader and evaluator read ``str(answer)``, so answers are coerced with ``str()`` and hops with
``int()`` the same way, each coercion counted. The question files cover all of v1.0-trainval;
questions whose sample is not in the loaded nuScenes version (e.g. v1.0-mini) are skipped and
counted, not an error.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from occvla.core.nuscenes_qa_vocabulary import TEMPLATE_TYPES, QAPair
from occvla.data.errors import DataFormatError
from occvla.data.safe_names import check_name

QA_FILENAME = "NuScenes_{split}_questions.json"
@dataclass
class QAFile:
    """One question file read: its questions by sample and what reading it changed or left out."""

    by_sample: dict[str, list[QAPair]] = field(default_factory=dict)
    # answers_coerced_to_str / num_hops_coerced_to_int / skipped_sample_not_in_version
    counts: Counter = field(default_factory=Counter)
    # Malformed records left out with `skip_bad`: {"key": "qa:<file>:questions[<i>]", "reason": ...}
    skipped: list[dict] = field(default_factory=list)


def qa_path(qa_root: Path, split: str) -> Path:
    return Path(qa_root) / QA_FILENAME.format(split=split)


def _string_field(record: dict, name: str, where: str) -> str:
    value = record.get(name)
    if not isinstance(value, str) or not value:
        raise DataFormatError(f"{where} field {name!r} must be a non-empty string, got {value!r}")
    return value


def _answer(value, where: str) -> tuple[str, bool]:
    """(answer, coerced): a string, or a count stored as a JSON number (-> str, as the official
    evaluator's str(answer)). Booleans and floats are no vocabulary word: an error."""
    if isinstance(value, str) and value:
        return value, False
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return str(value), True
    raise DataFormatError(f"{where} field 'answer' must be a string or a count (integer >= 0), got {value!r}")


def _num_hop(value, where: str) -> tuple[int, bool]:
    """(hops, coerced): an integer, or one written as a string of digits (-> int())."""
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value, False
    if isinstance(value, str) and value.strip().isdecimal():  # isdigit() would pass "²", which int() refuses
        return int(value), True
    raise DataFormatError(f"{where} field 'num_hop' must be an integer >= 0, got {value!r}")


def parse_qa_record(record, index: int, path: Path) -> tuple[QAPair, Counter]:
    """One question of a file, validated and coerced; raises DataFormatError naming the file, the
    record (index and sample token) and the field."""
    if not isinstance(record, dict):
        raise DataFormatError(f"{path}: questions[{index}] is not an object")
    token = record.get("sample_token")
    where = f"{path}: questions[{index}]" + (f" (sample_token {token!r})" if isinstance(token, str) else "")
    sample_token = check_name(_string_field(record, "sample_token", where), f"{where} field 'sample_token'")
    question = _string_field(record, "question", where)
    template_type = _string_field(record, "template_type", where)
    if template_type not in TEMPLATE_TYPES:
        raise DataFormatError(f"{where} field 'template_type' {template_type!r} is not one of {TEMPLATE_TYPES}")
    answer, answer_coerced = _answer(record.get("answer"), where)
    num_hop, hop_coerced = _num_hop(record.get("num_hop"), where)
    counts = Counter(answers_coerced_to_str=int(answer_coerced), num_hops_coerced_to_int=int(hop_coerced))
    return QAPair(sample_token, question, answer, num_hop, template_type), counts


def _questions(path: Path) -> list:
    if not path.is_file():
        raise DataFormatError(f"{path}: NuScenes-QA question file is missing")
    try:
        content = json.loads(path.read_text())
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of over 4300 digits
        raise DataFormatError(f"{path}: NuScenes-QA file is not valid JSON ({exc})") from exc
    questions = content.get("questions") if isinstance(content, dict) else None
    if not isinstance(questions, list):
        raise DataFormatError(f"{path}: NuScenes-QA file needs a 'questions' list")
    return questions


def load_qa(path: Path) -> list[QAPair]:
    """All questions of one file, validated and coerced (see parse_qa_record)."""
    path = Path(path)
    return [parse_qa_record(record, i, path)[0] for i, record in enumerate(_questions(path))]


def read_qa_file(path: Path, known_samples: set[str], skip_bad: bool = False) -> QAFile:
    """The questions of one file grouped by sample, those of samples outside `known_samples` (the
    loaded nuScenes version's) skipped; every record is validated, skipped or not. A malformed record
    raises DataFormatError, or with `skip_bad` is left out and listed in `skipped` with its reason."""
    path = Path(path)
    out = QAFile()
    out.counts.update(answers_coerced_to_str=0, num_hops_coerced_to_int=0, skipped_sample_not_in_version=0)
    for i, record in enumerate(_questions(path)):
        try:
            pair, counts = parse_qa_record(record, i, path)
        except DataFormatError as exc:
            if not skip_bad:
                raise
            out.skipped.append({"key": f"qa:{path.name}:questions[{i}]", "reason": str(exc)})
            continue
        out.counts.update(counts)
        if pair.sample_token not in known_samples:
            out.counts["skipped_sample_not_in_version"] += 1
            continue
        out.by_sample.setdefault(pair.sample_token, []).append(pair)
    return out
