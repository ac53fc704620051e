"""Meta-action accuracy (paper Table 4) on a hand case."""

import pytest
import torch

from occvla.core.meta_action import DirectionAction as D
from occvla.core.meta_action import MetaAction
from occvla.core.meta_action import VelocityAction as V
from occvla.metrics import MetaActionAccuracyMetric

# (gt velocity, gt direction, pred velocity, pred direction)
CASES = [
    (V.ACCELERATE, D.GO_STRAIGHT, V.ACCELERATE, D.GO_STRAIGHT),  # both right
    (V.DECELERATE, D.TURN_LEFT, V.DECELERATE, D.TURN_RIGHT),  # velocity right
    (V.MAINTAIN_SPEED, D.STOP, V.DECELERATE, D.STOP),  # direction right
    (V.MAINTAIN_SPEED, D.GO_STRAIGHT, V.ACCELERATE, D.CHANGE_LANE_LEFT),  # both wrong
    (V.DECELERATE, D.TURN_LEFT, V.DECELERATE, D.TURN_LEFT),  # both right
]


def _ids(col):
    return torch.tensor([int(c[col]) for c in CASES])


def test_table_4_numbers_on_a_hand_case():
    metric = MetaActionAccuracyMetric()
    metric.update(_ids(2), _ids(3), _ids(0), _ids(1))
    r = metric.compute()
    # velocity right in cases 0, 1, 4 -> 3/5 = 60 %; direction right in 0, 2, 4 -> 60 %;
    # average (60 + 60) / 2 = 60 %; both right in 0 and 4 -> 40 %.
    assert (r.velocity_accuracy_pct, r.direction_accuracy_pct) == (60.0, 60.0)
    assert r.average_pct == 60.0 and r.overall_pct == 40.0
    assert r.num_frames == 5 and r.num_unparsed == 0
    # Rows = ground truth: maintain speed (2 frames) was predicted decelerate once, accelerate once.
    assert r.velocity_confusion[V.MAINTAIN_SPEED] == (0, 1, 1)
    assert r.velocity_recall_pct == {"maintain speed": 0.0, "accelerate": 100.0, "decelerate": 100.0}
    # turn left (2 frames): once right, once turn right -> 50 %. Turn right is absent: None.
    assert r.direction_recall_pct["turn left"] == 50.0 and r.direction_recall_pct["turn right"] is None
    assert r.direction_confusion[D.TURN_LEFT][D.TURN_RIGHT] == 1


def test_update_from_parsed_actions_counts_unparsed_texts():
    metric = MetaActionAccuracyMetric()
    predicted = [MetaAction(c[2], c[3]) for c in CASES]
    metric.update_from_actions(predicted, _ids(0), _ids(1), parsed=[True, True, False, True, True])
    r = metric.compute()
    assert r.overall_pct == 40.0 and r.num_unparsed == 1


def test_bad_ids_are_clear_errors_and_empty_is_none():
    metric = MetaActionAccuracyMetric()
    assert metric.compute().velocity_accuracy_pct is None
    with pytest.raises(ValueError, match="pred_direction_B holds ids outside"):
        metric.update(torch.tensor([0]), torch.tensor([6]), torch.tensor([0]), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"gt_direction_B must have shape \(1,\)"):
        metric.update(torch.tensor([0]), torch.tensor([0]), torch.tensor([0]), torch.tensor([0, 1]))
