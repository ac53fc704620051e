"""The summary JSON beside the annotations (`<out>.summary.json`): what the file holds (frames,
flagged by reason, tokens, the prompt versions and models), this run's requests and cost, and the
LLM direction's agreement with the deterministic labeller per class."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from occvla.atomic_write import write_text_atomic
from occvla.core.meta_action import DirectionAction, parse_meta_action
from occvla.data.annotated_cot import AnnotationRecord


def flag_kind(flag: str) -> str:
    """A flag's reason without its particulars ("meta action", "not in the annotations", ...)."""
    return flag.split(":", 1)[0]


@dataclass
class RunTally:
    """What this run did (the file's contents are counted from the file)."""

    frames_planned: int = 0  # annotatable frames in the split (after --max-frames)
    frames_skipped_done: int = 0  # already in the file when the run started
    frames_written: int = 0
    requests_sent: int = 0
    prompt_tokens: int = 0  # of the requests sent in this run
    completion_tokens: int = 0
    cost: float = 0.0
    failed: dict[str, str] = field(default_factory=dict)  # sample token -> reason
    direction_unreadable: int = 0
    stopped_by_max_cost: bool = False


def direction_agreement(records: list[AnnotationRecord]) -> dict:
    """Per deterministic direction class: frames with an LLM direction, how many agree."""
    table: dict[str, Counter] = {d.name: Counter() for d in DirectionAction}
    for record in records:
        if record.llm_direction is None:
            continue
        truth = parse_meta_action(record.meta_action)
        if not truth.parsed:
            continue
        row = table[truth.action.direction.name]
        row["frames"] += 1
        row["agree"] += record.llm_direction == truth.action.direction.name
    out = {name: {"frames": c["frames"], "agree": c["agree"],
                  "rate": round(c["agree"] / c["frames"], 4) if c["frames"] else None} for name, c in table.items()}
    total = sum(c["frames"] for c in table.values())
    out["all"] = {"frames": total, "agree": sum(c["agree"] for c in table.values()),
                  "rate": round(sum(c["agree"] for c in table.values()) / total, 4) if total else None}
    return out


def build_summary(records: dict[str, AnnotationRecord], tally: RunTally, annotations: Path, prices) -> dict:
    values = list(records.values())
    return {
        "annotations": str(annotations),
        "frames_done": len(values),
        "frames_flagged": sum(r.flagged for r in values),
        "flagged_by_reason": dict(sorted(Counter(flag_kind(f) for r in values for f in set(r.flags)).items())),
        "prompt_versions": sorted({r.prompt_version for r in values}),
        "models": sorted({r.model for r in values}),
        "tokens_in_file": {"prompt": sum(r.prompt_tokens for r in values),
                           "completion": sum(r.completion_tokens for r in values)},
        "this_run": {
            "frames_planned": tally.frames_planned, "frames_already_done": tally.frames_skipped_done,
            "frames_written": tally.frames_written, "frames_failed": len(tally.failed),
            "failed": dict(sorted(tally.failed.items())), "requests_sent": tally.requests_sent,
            "prompt_tokens": tally.prompt_tokens, "completion_tokens": tally.completion_tokens,
            "cost": round(tally.cost, 6), "price_per_1k_input": prices.per_1k_input,
            "price_per_1k_output": prices.per_1k_output, "stopped_by_max_cost": tally.stopped_by_max_cost,
            "direction_replies_unreadable": tally.direction_unreadable,
        },
        "llm_direction_agreement": direction_agreement(values),
    }


def write_summary(path: Path, summary: dict) -> None:
    write_text_atomic(path, json.dumps(summary, indent=2, sort_keys=True) + "\n", fsync=True)
