"""NuScenes-QA accuracy: exact match, overall, per template type and per type x hop.

Answers are compared after `normalize_answer`: lower-case, surrounding whitespace stripped, one
final period removed (then whitespace stripped again). Nothing else is forgiven — NuScenes-QA's
answers are a closed vocabulary ("0"-"10", yes, no, class names, status words), so "two" is not
"2" and "a car" is not "car": a model must answer in the vocabulary.

Groups: template types `QA_TEMPLATE_TYPES` (as in the NuScenes-QA files' `template_type`) and hops
`QA_HOPS` (`num_hop` 0 -> "h0", 1 -> "h1"). "all" for a type pools its two hops; the overall
accuracy pools every question (a question-weighted mean, as NuScenes-QA and the paper report it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from occvla.core.nuscenes_qa_vocabulary import TEMPLATE_TYPES, QAPair
from occvla.metrics.accumulator import PERCENT, SumAccumulator

QA_TEMPLATE_TYPES: tuple[str, ...] = TEMPLATE_TYPES  # the data layer's list, in the paper's order
QA_HOPS: tuple[int, ...] = (0, 1)
_FINAL_PERIOD = "."


def normalize_answer(answer: str) -> str:
    text = answer.strip().lower()
    if text.endswith(_FINAL_PERIOD):
        text = text[: -len(_FINAL_PERIOD)].rstrip()
    return text


def answers_match(predicted: str, reference: str) -> bool:
    return normalize_answer(predicted) == normalize_answer(reference)


@dataclass(frozen=True)
class QAGroupAccuracy:
    """Accuracy in percent per hop and pooled; None where the group holds no question."""

    h0_pct: float | None
    h1_pct: float | None
    all_pct: float | None
    num_h0: int
    num_h1: int


@dataclass(frozen=True)
class QAResult:
    accuracy_pct: float | None  # all questions pooled
    by_type: dict[str, QAGroupAccuracy]  # keys: QA_TEMPLATE_TYPES, in that order
    num_questions: int


def _pct(correct: int, total: int) -> float | None:
    return None if total == 0 else correct / total * PERCENT


class QAAccuracyMetric(SumAccumulator):
    """update(predicted answers, reference answers, template types, hop counts), one entry per question."""

    def __init__(self, process_group=None, sync: bool = True) -> None:
        super().__init__(process_group, sync)
        shape = (len(QA_TEMPLATE_TYPES), len(QA_HOPS))
        self._add_state("correct_TH", torch.zeros(shape, dtype=torch.int64))
        self._add_state("total_TH", torch.zeros(shape, dtype=torch.int64))

    def update(
        self,
        predicted: Sequence[str],
        references: Sequence[str],
        template_types: Sequence[str],
        num_hops: Sequence[int],
    ) -> None:
        n = len(references)
        for name, seq in (
            ("predicted", predicted),
            ("template_types", template_types),
            ("num_hops", num_hops),
        ):
            if len(seq) != n:
                raise ValueError(f"{name} has {len(seq)} entries, references has {n}")
        correct = torch.zeros_like(self._state("correct_TH"), device="cpu")
        total = torch.zeros_like(correct)
        for i, (pred, ref, ttype, hop) in enumerate(
            zip(predicted, references, template_types, num_hops, strict=True)
        ):
            if ttype not in QA_TEMPLATE_TYPES:
                raise ValueError(f"question {i}: template_type {ttype!r} is not one of {QA_TEMPLATE_TYPES}")
            if isinstance(hop, bool) or hop not in QA_HOPS:
                raise ValueError(f"question {i}: num_hop {hop!r} is not one of {QA_HOPS}")
            if not isinstance(pred, str) or not isinstance(ref, str):
                raise ValueError(
                    f"question {i}: answers must be strings, got {type(pred).__name__}, {type(ref).__name__}"
                )
            t, h = QA_TEMPLATE_TYPES.index(ttype), QA_HOPS.index(hop)
            total[t, h] += 1
            correct[t, h] += int(answers_match(pred, ref))
        device = self._state("total_TH").device
        self._states["correct_TH"] += correct.to(device)
        self._states["total_TH"] += total.to(device)

    def update_from_pairs(self, predicted: Sequence[str], pairs: Sequence[QAPair]) -> None:
        """Same as `update`, with the references, types and hops read from the data layer's QA pairs."""
        self.update(
            predicted,
            [p.answer for p in pairs],
            [p.template_type for p in pairs],
            [p.num_hop for p in pairs],
        )

    def compute(self) -> QAResult:
        s = self._reduced_states()
        correct, total = s["correct_TH"], s["total_TH"]
        by_type = {}
        for t, name in enumerate(QA_TEMPLATE_TYPES):
            c0, c1 = (int(v) for v in correct[t])
            n0, n1 = (int(v) for v in total[t])
            by_type[name] = QAGroupAccuracy(
                h0_pct=_pct(c0, n0), h1_pct=_pct(c1, n1), all_pct=_pct(c0 + c1, n0 + n1), num_h0=n0, num_h1=n1
            )
        n = int(total.sum())
        return QAResult(accuracy_pct=_pct(int(correct.sum()), n), by_type=by_type, num_questions=n)
