"""What a meta-action predictor scores without a VLM: classifiers trained on the train split's frames and
scored on the val frames the model is scored on, against the same (labeller's) meta actions.

* ego state only: the ego's own motion over the past 2 s (history waypoints and their valid flags,
  velocity, acceleration) and the past meta action the prompt states: what the VLM's prompt gives it
  before it looks at a single pixel;
* visible scene: the same, plus the synthetic world's true visible scene features of the frame (lead
  gap and speed, free neighbour lanes, crosswalk, intersection distance, painted arrows, ...:
  `sim.scenario`), i.e. an upper reference for what reading the 6 images perfectly could give. It exists
  only for a synthetic world (the simulator is re-run from the world's seed: no real log has these).

Both are scikit-learn's HistGradientBoostingClassifier (the learnability ceiling's model,
benchmarks/labeller_ceiling.py), one for velocity and one for direction; "both right" is the frame-level
accuracy the model's Table-4 number is (`meta_overall_acc_pct`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier

from occvla.core.meta_action import MetaAction
from occvla.data.records import FrameRecord
from occvla.eval.ego_status_planner import ego_status_values
from occvla.sim.scenario import simulate_scene
from occvla.sim.synth import scene_name

_UNKNOWN_PAST = -1.0  # the prompt's "unknown" past action (too little history)
_BOOSTING_ITERATIONS = 100  # as the ceiling benchmark's


@dataclass(frozen=True)
class ClassifierScore:
    name: str
    velocity_acc_pct: float
    direction_acc_pct: float
    both_right_pct: float
    frames: int


def ego_state_features(record: FrameRecord) -> list[float]:
    past = record.past_meta_action
    return [*ego_status_values(record),
            _UNKNOWN_PAST if past is None else float(past.velocity),
            _UNKNOWN_PAST if past is None else float(past.direction)]


def visible_scene_features(world_seed: int, frames_per_scene: int, records: Sequence[FrameRecord],
                           world_version: int = 1) -> dict[tuple[str, int], list[float]]:
    """(scene name, key-frame index) -> the simulator's true visible scene features of that frame
    (the world's version decides which simulator and which features: re-simulating a version 2
    world as version 1 would give another scene)."""
    wanted = {r.scene_name for r in records}
    features: dict[tuple[str, int], list[float]] = {}
    index = 0
    while wanted:
        name = scene_name(index)
        if name in wanted:
            sim = simulate_scene(world_seed, index, frames_per_scene, world_version)
            for frame, values in enumerate(sim.features):
                features[(name, frame)] = [float(v) for v in values.values()]
            wanted.discard(name)
        index += 1
        if index > 100_000:
            raise ValueError(f"scenes not in a synthetic world of seed {world_seed}: {sorted(wanted)[:5]}")
    return features


def _labelled(records: Sequence[FrameRecord]) -> list[FrameRecord]:
    return [r for r in records if r.meta_action is not None]


def _fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_val: np.ndarray) -> np.ndarray:
    classes = np.unique(y_train)
    if len(classes) == 1:  # one class in the training frames: a classifier can only say it
        return np.full(len(x_val), classes[0])
    # scikit-learn's leaf minimum (20) is for thousands of frames; a demo split has tens, where it
    # would allow no split at all
    leaf = min(20, max(2, len(y_train) // 20))
    model = HistGradientBoostingClassifier(max_iter=_BOOSTING_ITERATIONS, min_samples_leaf=leaf, random_state=0)
    return model.fit(x_train, y_train).predict(x_val)


def score_classifier(name: str, train: Sequence[FrameRecord], val: Sequence[FrameRecord],
                     features: Mapping[tuple[str, int], list[float]] | None = None) -> ClassifierScore:
    """Fit on the labelled train frames, score on the labelled val frames. `features`: None for the ego
    state only, else the `visible_scene_features` of both splits' scenes (appended)."""
    train, val = _labelled(train), _labelled(val)
    if not train or not val:
        raise ValueError(f"{name}: needs labelled frames in both splits (train {len(train)}, val {len(val)})")

    def x(records: list[FrameRecord]) -> np.ndarray:
        rows = []
        for r in records:
            row = ego_state_features(r)
            if features is not None:
                row += features[(r.scene_name, r.frame_index)]
            rows.append(row)
        return np.asarray(rows, dtype=np.float64)

    def y(records: list[FrameRecord], part: str) -> np.ndarray:
        return np.asarray([int(getattr(r.meta_action, part)) for r in records])

    x_train, x_val = x(train), x(val)
    right = {}
    for part in ("velocity", "direction"):
        right[part] = _fit_predict(x_train, y(train, part), x_val) == y(val, part)
    both = right["velocity"] & right["direction"]
    return ClassifierScore(name, 100.0 * float(right["velocity"].mean()), 100.0 * float(right["direction"].mean()),
                           100.0 * float(both.mean()), len(val))


def majority_score(train: Sequence[FrameRecord], val: Sequence[FrameRecord]) -> ClassifierScore:
    """The train split's most frequent meta action, said for every val frame (a class share)."""
    train, val = _labelled(train), _labelled(val)
    if not train or not val:
        raise ValueError(f"majority: needs labelled frames in both splits (train {len(train)}, val {len(val)})")
    counts = Counter(r.meta_action.joint_id for r in train)
    top = MetaAction.from_joint_id(min(counts, key=lambda joint: (-counts[joint], joint)))  # ties: lowest id
    v = np.asarray([r.meta_action.velocity == top.velocity for r in val])
    d = np.asarray([r.meta_action.direction == top.direction for r in val])
    return ClassifierScore(f"majority ({top.velocity.text}, {top.direction.text})", 100.0 * float(v.mean()),
                           100.0 * float(d.mean()), 100.0 * float((v & d).mean()), len(val))
