"""NuScenes-QA exact-match accuracy grouped by template type and hop."""

import pytest

from occvla.metrics import QAAccuracyMetric, normalize_answer


def test_normalisation_forgives_case_whitespace_and_one_final_period_only():
    assert normalize_answer("  Yes. ") == "yes"
    assert normalize_answer("Not Standing") == "not standing"
    assert normalize_answer("2") == "2"
    assert normalize_answer("two") != normalize_answer("2")
    assert normalize_answer("a car") != normalize_answer("car")
    assert normalize_answer("yes..") == "yes."  # only one period is stripped


def test_grouping_by_type_and_hop():
    # (prediction, reference, type, hop)
    rows = [
        ("Yes.", "yes", "exist", 0),  # right
        ("no", "yes", "exist", 0),  # wrong
        ("yes", "yes", "exist", 1),  # right
        ("3", "2", "count", 0),  # wrong
        ("2", "2", "count", 1),  # right
        ("two", "2", "count", 1),  # wrong: not in the vocabulary
        ("car", "car", "object", 1),  # right
        ("moving", "parked", "status", 0),  # wrong
        ("no", "no", "comparison", 1),  # right
        ("yes", "no", "comparison", 1),  # wrong
    ]
    metric = QAAccuracyMetric()
    metric.update(*map(list, zip(*rows[:4], strict=True)))  # two batches pool like one
    metric.update(*map(list, zip(*rows[4:], strict=True)))
    r = metric.compute()
    assert r.num_questions == 10
    assert r.accuracy_pct == pytest.approx(50.0)  # 5 of 10
    exist = r.by_type["exist"]
    assert (exist.h0_pct, exist.h1_pct, exist.num_h0, exist.num_h1) == (50.0, 100.0, 2, 1)
    assert exist.all_pct == pytest.approx(200 / 3)  # 2 of 3, question-weighted, not (50 + 100) / 2
    count = r.by_type["count"]
    assert (count.h0_pct, count.h1_pct, count.all_pct) == (0.0, 50.0, pytest.approx(100 / 3))
    obj = r.by_type["object"]
    assert (obj.h0_pct, obj.h1_pct, obj.all_pct) == (None, 100.0, 100.0)  # no h0 question: None, not 0
    assert r.by_type["status"].all_pct == 0.0 and r.by_type["status"].h1_pct is None
    assert r.by_type["comparison"].h1_pct == 50.0
    assert list(r.by_type) == ["exist", "count", "object", "status", "comparison"]


def test_bad_questions_are_named():
    metric = QAAccuracyMetric()
    with pytest.raises(ValueError, match="question 1: template_type 'color'"):
        metric.update(["yes", "red"], ["yes", "red"], ["exist", "color"], [0, 0])
    with pytest.raises(ValueError, match="question 0: num_hop 2"):
        metric.update(["yes"], ["yes"], ["exist"], [2])
    with pytest.raises(ValueError, match="predicted has 1 entries"):
        metric.update(["yes"], ["yes", "no"], ["exist", "exist"], [0, 0])
    assert metric.compute().accuracy_pct is None  # nothing half-counted from the failed updates


def test_update_from_the_data_layers_qa_pairs():
    from occvla.core.nuscenes_qa_vocabulary import QAPair

    pairs = [
        QAPair("tok-a", "Are there any cars?", "yes", 0, "exist"),
        QAPair("tok-a", "How many buses are there?", "0", 1, "count"),
    ]
    metric = QAAccuracyMetric()
    metric.update_from_pairs(["Yes", "1"], pairs)
    r = metric.compute()
    assert r.by_type["exist"].h0_pct == 100.0 and r.by_type["count"].h1_pct == 0.0 and r.accuracy_pct == 50.0
