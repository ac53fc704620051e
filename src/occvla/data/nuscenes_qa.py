"""NuScenes-QA question files: ``NuScenes_{train,val}_questions.json`` holding
``{"info": ..., "questions": [{"split", "sample_token", "question", "answer", "num_hop",
"template_type"}, ...]}``. Answers come from a closed vocabulary; accuracy is exact match."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from occvla.data.errors import DataFormatError

QA_FILENAME = "NuScenes_{split}_questions.json"
TEMPLATE_TYPES: tuple[str, ...] = ("exist", "count", "object", "status", "comparison")
# nuScenes attribute -> the status word of NuScenes-QA's closed answer vocabulary.
STATUS_BY_ATTRIBUTE: dict[str, str] = {
    "vehicle.moving": "moving",
    "vehicle.parked": "parked",
    "vehicle.stopped": "stopped",
    "pedestrian.moving": "moving",
    "pedestrian.standing": "standing",
    "pedestrian.sitting_lying_down": "not standing",
    "cycle.with_rider": "with rider",
    "cycle.without_rider": "without rider",
}
STATUSES: tuple[str, ...] = tuple(sorted(set(STATUS_BY_ATTRIBUTE.values())))
_REQUIRED_FIELDS = {"sample_token": str, "question": str, "answer": str, "num_hop": int, "template_type": str}


@dataclass(frozen=True)
class QAPair:
    sample_token: str
    question: str
    answer: str
    num_hop: int
    template_type: str


def qa_path(qa_root: Path, split: str) -> Path:
    return Path(qa_root) / QA_FILENAME.format(split=split)


def load_qa(path: Path) -> list[QAPair]:
    """All questions of one file, validated; raises DataFormatError naming the file, the record
    index and the field."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: NuScenes-QA question file is missing")
    try:
        content = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: NuScenes-QA file is not valid JSON ({exc})") from exc
    questions = content.get("questions") if isinstance(content, dict) else None
    if not isinstance(questions, list):
        raise DataFormatError(f"{path}: NuScenes-QA file needs a 'questions' list")
    pairs = []
    for i, record in enumerate(questions):
        if not isinstance(record, dict):
            raise DataFormatError(f"{path}: questions[{i}] is not an object")
        for field, kind in _REQUIRED_FIELDS.items():
            value = record.get(field)
            # bool is an int subclass; a boolean hop count is still a malformed record.
            if not isinstance(value, kind) or isinstance(value, bool):
                raise DataFormatError(
                    f"{path}: questions[{i}] field {field!r} must be {kind.__name__}, got {value!r}"
                )
        if record["template_type"] not in TEMPLATE_TYPES:
            raise DataFormatError(
                f"{path}: questions[{i}] template_type {record['template_type']!r} is not one of {TEMPLATE_TYPES}"
            )
        pairs.append(QAPair(**{field: record[field] for field in _REQUIRED_FIELDS}))
    return pairs
