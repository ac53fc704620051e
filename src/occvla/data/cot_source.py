"""Where a prepared frame's CoT target comes from: the template (`cot.format_cot`), or with
`prepare --cot-from FILE` the LLM-written chain that `annotated_cot.choose_chains` picks for it
(unflagged, or accepted / edited in review).

The rule per frame with a meta action: the chosen chain when the file chose one for it and that chain
still fits the frame (it parses with `parse_cot` and ends in the frame's own meta action: a split
re-prepared with another labeller, or a person's edit that changed the action, would otherwise train
on an action the label contradicts); the template otherwise, counted in summary.json by why
(`cot_source`, `cot_template_because`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from occvla.core.meta_action import MetaAction
from occvla.data.annotated_cot import (
    ChosenChain,
    choose_chains,
    decisions_dir,
    read_annotations,
    read_decisions,
)
from occvla.data.cot import CoTParseError, parse_cot

SOURCE_TEMPLATE = "template"
# why a frame kept the template although the file names it
NOT_IN_FILE = "not in the annotations file"
CHAIN_DOES_NOT_PARSE = "chosen chain does not parse"
CHAIN_OTHER_ACTION = "chosen chain ends in another meta action than the frame's label"


@dataclass(frozen=True)
class AnnotatedChains:
    path: Path
    chosen: dict[str, ChosenChain] = field(default_factory=dict)
    excluded: dict[str, str] = field(default_factory=dict)  # sample token -> why (choose_chains' reason)
    prompt_versions: tuple[str, ...] = ()
    models: tuple[str, ...] = ()
    frames_in_file: int = 0
    frames_reviewed: int = 0

    @classmethod
    def load(cls, path: Path) -> AnnotatedChains:
        path = Path(path)
        records = read_annotations(path)
        decisions = read_decisions(decisions_dir(path))
        chosen, excluded = choose_chains(records, decisions)
        return cls(path, chosen, excluded, tuple(sorted({r.prompt_version for r in records.values()})),
                   tuple(sorted({r.model for r in records.values()})), len(records),
                   sum(t in records for t in decisions))

    def target(self, token: str, action: MetaAction, template: str) -> tuple[str, str, str | None]:
        """(CoT target, its source, why the template was kept or None)."""
        choice = self.chosen.get(token)
        if choice is None:
            reason = self.excluded.get(token, NOT_IN_FILE)
            return template, SOURCE_TEMPLATE, _reason_kind(reason)
        try:
            cot = parse_cot(choice.chain)
        except CoTParseError:
            return template, SOURCE_TEMPLATE, CHAIN_DOES_NOT_PARSE
        if cot.action != action:
            return template, SOURCE_TEMPLATE, CHAIN_OTHER_ACTION
        return choice.chain, choice.source, None

    def provenance(self) -> dict:
        return {"annotations": str(self.path.resolve()), "decisions": str(decisions_dir(self.path).resolve()),
                "prompt_versions": list(self.prompt_versions), "models": list(self.models),
                "frames_in_file": self.frames_in_file, "frames_reviewed": self.frames_reviewed}


def _reason_kind(reason: str) -> str:
    """choose_chains' reason without the particular flags ("flagged, not reviewed")."""
    if reason.startswith("flagged ("):
        return "flagged, not reviewed"
    return reason
