"""Inference builds an Observation only (no fabricated label), through the same processor as the dataset:
the model's inputs apart from its targets (issue 12), on a micro synthetic world and a tiny random model."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from occvla.constants import CAMERA_NAMES, FUTURE_STEPS, HISTORY_STEPS
from occvla.data.batch import DrivingBatch, Observation, Targets
from occvla.data.records import read_index, read_record
from occvla.data.tokenizer import load_tokenizer
from occvla.eval.predict import (
    frame_dataset,
    predict_frame,
    query_from_images,
    query_from_split,
    read_ego_state,
)
from occvla.models.occvla import OccVLA
from occvla.models.presets import preset

# The Observation is what inference may be given; every one of these is an input, none a label.
OBSERVATION_FIELDS = {"images_BVCHW", "prompt_ids_BP", "prompt_mask_BP", "ego_history_BT2", "history_valid_BT",
                      "velocity_B2", "acceleration_B2"}
TARGET_FIELDS = {"occ_labels_BXYZ", "occ_mask_BXYZ", "ego_future_BT2", "future_valid_BT", "meta_velocity_B",
                 "meta_direction_B", "meta_action_valid_B", "input_ids_BL", "attention_mask_BL", "token_type_ids_BL",
                 "labels_BL", "label_weights_BL"}


def test_the_observation_holds_no_label_field_and_the_batch_pairs_it_with_the_targets():
    assert {f.name for f in dataclasses.fields(Observation)} == OBSERVATION_FIELDS
    assert {f.name for f in dataclasses.fields(Targets)} == TARGET_FIELDS
    batch_fields = {f.name for f in dataclasses.fields(DrivingBatch)}
    assert batch_fields == {"observation", "targets", "sample_tokens", "prompt_texts", "target_texts", "tasks"}


@pytest.fixture(scope="module")
def world(write_micro_prepared):
    torch.manual_seed(0)
    _, prepared = write_micro_prepared(2, 12)
    val = prepared / "val"
    tokenizer = load_tokenizer(val / "tokenizer")
    config = preset("tiny").with_tokenizer(tokenizer)
    model = OccVLA(config).attach_tokenizer(tokenizer).eval()
    # What predict() reads of a loaded run (eval.trained_model.TrainedModel), without a checkpoint on disk.
    trained = SimpleNamespace(model=model, tokenizer=tokenizer, config=config, checkpoint=Path("random-init"), step=0)
    index = read_index(val)
    frame = HISTORY_STEPS  # the first frame with a full history: an ego-state JSON gives all 4 points
    record = read_record(val, index.entries[frame].sample_token)
    assert all(record.history_valid)
    by_name = {c.name: Path(index.nuscenes_dataroot) / c.path for c in record.cameras}
    return SimpleNamespace(val=val, trained=trained, frame=frame, record=record,
                           images={name: by_name[name] for name in CAMERA_NAMES})


def _ego_json(record, path: Path) -> Path:
    path.write_text(json.dumps({
        "ego_history": [list(p) for p in record.ego_history], "velocity": list(record.velocity),
        "acceleration": list(record.acceleration),
        "past_meta_action": {"velocity": record.past_meta_action.velocity.text,
                             "direction": record.past_meta_action.direction.text}}))
    return path


def test_predict_runs_on_an_observation_of_raw_images_and_ego_state_without_any_label(world, tmp_path):
    assert all(p.suffix == ".jpg" for p in world.images.values())
    ego = read_ego_state(_ego_json(world.record, tmp_path / "ego.json"))
    query = query_from_images(world.trained, world.images, ego)
    observation = query.observation
    assert type(observation) is Observation and observation.batch_size == 1
    assert observation.images_BVCHW.shape == (1, len(CAMERA_NAMES), 3, 112, 112)
    assert observation.history_valid_BT.all() and observation.prompt_mask_BP.all()  # one row: no padding
    with torch.inference_mode():
        direct = world.trained.model.predict(observation, max_new_tokens=8)
    assert len(direct.texts) == 1 and direct.waypoints_BT2.shape == (1, FUTURE_STEPS, 2)
    result = predict_frame(world.trained, query, with_occupancy=False, out_dir=None, source={"kind": "images"})
    assert result["prompt"] == world.record.cot.prompt
    assert len(result["waypoints"]) == FUTURE_STEPS and all(math.isfinite(v) for p in result["waypoints"] for v in p)


def test_the_dataset_and_predict_give_the_same_tensors_for_the_same_jpeg(world, tmp_path):
    """One processor: the normalised images (bit for bit), the prompt ids and the ego state of the
    prepared frame equal those predict builds from its 6 JPEGs and an ego-state JSON."""
    dataset = frame_dataset(world.trained, world.val)
    from_split = query_from_split(dataset, world.frame).observation
    assert torch.equal(dataset[world.frame].images_VCHW, from_split.images_BVCHW[0])
    ego = read_ego_state(_ego_json(world.record, tmp_path / "ego.json"))
    from_images = query_from_images(world.trained, world.images, ego).observation
    for field in OBSERVATION_FIELDS:
        a, b = getattr(from_split, field), getattr(from_images, field)
        assert a.dtype == b.dtype and torch.equal(a, b), field
