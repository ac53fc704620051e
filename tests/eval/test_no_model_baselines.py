"""The references a model is judged against without any model: the ego-status MLP planner (AD-MLP) and
the ego-state / visible-scene meta-action classifiers (issue 13, part 4)."""

import dataclasses
import json
import types

import numpy as np
import pytest
import torch

from occvla.constants import FUTURE_STEPS, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.data.records import read_index, read_record
from occvla.eval.ego_status_planner import EgoStatusPlannerConfig, plan_BT2, train_ego_status_planner
from occvla.eval.meta_action_classifiers import (
    majority_score,
    score_classifier,
    visible_scene_features,
)
from occvla.sim.scenario import simulate_scene


@pytest.fixture(scope="module")
def micro(write_micro_prepared):
    world, prepared = write_micro_prepared(4, 10)
    records = {split: [read_record(prepared / split, e.sample_token) for e in read_index(prepared / split).entries]
               for split in ("train", "val")}
    return world, records


def _moving(template, speed: float, lateral: float):
    """A record driving at `speed` m/s forward, drifting `lateral` m/s left, over its past and future."""
    times = KEYFRAME_DT_S * np.arange(1, FUTURE_STEPS + 1)
    past = -KEYFRAME_DT_S * np.arange(4, 0, -1)
    return dataclasses.replace(
        template, velocity=(speed, lateral), acceleration=(0.0, 0.0), history_valid=(True,) * 4,
        ego_history=tuple((speed * t, lateral * t) for t in past), future_valid=(True,) * FUTURE_STEPS,
        ego_future=tuple((speed * t, lateral * t) for t in times))


def test_the_ego_status_planner_learns_a_kinematic_world_and_is_deterministic(micro):
    _, records = micro
    rng = np.random.default_rng(0)
    template = records["train"][0]
    train = [_moving(template, float(s), float(y)) for s, y in zip(rng.uniform(0, 12, 64), rng.uniform(-1, 1, 64),
                                                                   strict=True)]
    val = [_moving(template, float(s), float(y)) for s, y in ((3.0, 0.0), (9.0, 0.5), (6.0, -0.5))]
    config = EgoStatusPlannerConfig(epochs=300)
    before = torch.random.get_rng_state()
    planner = train_ego_status_planner(train, config)
    assert torch.equal(before, torch.random.get_rng_state())  # the caller's RNG is untouched
    plan = plan_BT2(planner, val)
    truth = torch.tensor([r.ego_future for r in val], dtype=torch.float32)
    error = (plan - truth).norm(dim=-1).mean()
    stand_still = truth.norm(dim=-1).mean()
    assert error < 0.1 * stand_still, (float(error), float(stand_still))
    torch.testing.assert_close(plan_BT2(train_ego_status_planner(train, config), val), plan, rtol=0, atol=0)


def test_the_ego_status_planner_needs_a_future_to_learn(micro):
    _, records = micro
    blind = [dataclasses.replace(r, future_valid=(False,) * FUTURE_STEPS) for r in records["train"]]
    with pytest.raises(ValueError, match="no train frame has a future waypoint"):
        train_ego_status_planner(blind)


def test_an_action_the_prompt_states_is_learnt_by_the_ego_state_classifier(micro):
    _, records = micro
    actions = [MetaAction(VelocityAction(i % 3), DirectionAction(i % 2)) for i in range(40)]
    base = records["train"][0]
    # the label is the prompt's past action: readable from the ego state alone, not from a class share
    train = [dataclasses.replace(base, meta_action=a, past_meta_action=a) for a in actions]
    val = [dataclasses.replace(base, meta_action=a, past_meta_action=a) for a in actions[:12]]
    score = score_classifier("ego state only", train, val)
    assert (score.velocity_acc_pct, score.direction_acc_pct, score.both_right_pct, score.frames) == (100, 100, 100, 12)
    majority = majority_score(train, val)
    # 40 frames: velocity 0 on 14, direction 0 on 20; (0, 0) on 7 (i % 6 == 0), the most frequent joint id
    assert majority.name == "majority (maintain speed, go straight)"
    assert majority.both_right_pct == pytest.approx(100 * 2 / 12)  # i = 0, 6 among the first 12
    unlabelled = [dataclasses.replace(r, meta_action=None) for r in val]
    with pytest.raises(ValueError, match="val 0"):
        score_classifier("ego state only", train, unlabelled)


def test_visible_scene_features_are_the_simulators_for_every_prepared_frame(micro):
    world, records = micro
    meta = json.loads((world / "synth_meta.json").read_text())
    frames = meta["args"]["frames_per_scene"]
    every = records["train"] + records["val"]
    features = visible_scene_features(meta["seed"], frames, every)
    assert all((r.scene_name, r.frame_index) in features for r in every)
    index = int(every[0].scene_name.split("-")[1])
    sim = simulate_scene(meta["seed"], index, frames)
    assert features[(every[0].scene_name, every[0].frame_index)] == list(sim.features[every[0].frame_index].values())
    score = score_classifier("visible scene", records["train"], records["val"], features)
    assert score.frames == sum(r.meta_action is not None for r in records["val"]) > 0
    assert 0 <= score.both_right_pct <= min(score.velocity_acc_pct, score.direction_acc_pct)


def test_visible_scene_features_of_a_causal_world_come_from_its_own_simulator():
    # a world written with --world-version 2 must be re-simulated as version 2: version 1 would give
    # another scene under the same name, with other features
    scene = types.SimpleNamespace(scene_name="scene-0001")
    features = visible_scene_features(7, 10, [scene], world_version=2)
    truth = simulate_scene(7, 1, 10, world_version=2).features
    assert [features[("scene-0001", f)] for f in range(10)] == [[float(v) for v in t.values()] for t in truth]
    assert features != visible_scene_features(7, 10, [scene])
