"""`cot_action_loss_weight`: the CoT's History and Meta action line tokens weigh more in the training
text loss. Checked at each layer it passes: the character spans (`cot.action_spans`), the token
weights (`TextLayout.encode`), the dataset (CoT items only, ids unchanged), the collated batch, the
model's weighted mean, and the stage task (training set weighted, validation set not)."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from occvla.data.cot import action_spans
from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import TextTask
from occvla.data.tokenizer import IGNORE_INDEX, TextLayout, build_tiny_tokenizer, load_tokenizer
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny

from ..support.random_batch import random_driving_batch

COT = ("Scene: car 12 m ahead (moving).\nHistory: decelerate, go straight.\n"
       "Reasoning: the ego lane is clear, so the ego vehicle will accelerate and go straight.\n"
       "Meta action: accelerate, go straight.")
PROMPT = "Past meta action: decelerate, go straight. Describe the scene and predict the ego vehicle's meta action."


def test_action_spans_are_the_history_and_meta_action_lines():
    spans = action_spans(COT)
    assert [COT[s:e] for s, e in spans] == ["History: decelerate, go straight.", "Meta action: accelerate, go straight."]
    assert action_spans("How many cars are there?") == ()


def test_layout_weighs_the_tokens_of_the_spans_and_keeps_the_ids():
    tokenizer = build_tiny_tokenizer([COT, PROMPT], vocab_size=400)
    layout = TextLayout(tokenizer, num_image_tokens=6, max_length=300)
    plain = layout.encode(PROMPT, COT)
    weighted = layout.encode(PROMPT, COT, weighted_spans=action_spans(COT), span_weight=5.0)
    assert plain.label_weights is None
    assert (weighted.input_ids, weighted.labels, weighted.token_type_ids) == (plain.input_ids, plain.labels, plain.token_type_ids)
    assert len(weighted.label_weights) == len(weighted.input_ids)
    n_prompt = len(weighted.prompt_ids)
    heavy = [i for i, w in enumerate(weighted.label_weights) if w == 5.0]
    assert set(weighted.label_weights) == {1.0, 5.0} and min(heavy) >= n_prompt
    # The weighted tokens spell exactly the two lines (a newline is its own token here).
    lines = tokenizer.decode([weighted.input_ids[i] for i in heavy])
    assert lines == "History: decelerate, go straight.Meta action: accelerate, go straight."
    assert weighted.label_weights[-1] == 1.0  # eos
    # Weight 1 or no spans: the unweighted encoding.
    assert layout.encode(PROMPT, COT, weighted_spans=action_spans(COT), span_weight=1.0).label_weights is None


@pytest.fixture(scope="module")
def tokenizer(micro_splits):
    return load_tokenizer(micro_splits["train"] / "tokenizer")


def test_the_dataset_weighs_cot_items_only_and_collates_ones_elsewhere(micro_splits, tokenizer):
    tasks = (TextTask.COT, TextTask.QA)
    plain = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=tasks), tokenizer)
    heavy = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=tasks, cot_action_loss_weight=4.0), tokenizer)
    cot = next(i for i in range(len(heavy)) if heavy[i].task == "cot")
    qa = next(i for i in range(len(heavy)) if heavy[i].task == "qa")
    assert heavy[qa].label_weights is None and plain[cot].label_weights is None
    assert heavy[cot].input_ids == plain[cot].input_ids
    batch = heavy.collate_fn([heavy[cot], heavy[qa]])
    weights, labels = batch.targets.label_weights_BL, batch.targets.labels_BL
    assert weights.shape == labels.shape and weights.dtype == torch.float32
    assert torch.all(weights[1] == 1.0)
    heavy_ids = batch.targets.input_ids_BL[0][weights[0] == 4.0]
    history, meta = (line for line in batch.target_texts[0].split("\n") if line.startswith(("History:", "Meta action:")))
    assert tokenizer.decode(heavy_ids) == history + meta
    assert plain.collate_fn([plain[cot], plain[qa]]).targets.label_weights_BL is None
    with pytest.raises(ValueError, match="cot_action_loss_weight must be a positive number"):
        DatasetConfig.tiny(cot_action_loss_weight=0.0)


def test_the_model_loss_is_the_weighted_token_mean():
    torch.manual_seed(0)
    config = tiny()
    model = OccVLA(config).eval()
    batch = random_driving_batch(config, batch_size=2)
    targets = batch.targets
    weights = torch.ones_like(targets.labels_BL, dtype=torch.float32)
    weights[0, -6:] = 3.0  # some labelled tokens of row 0 and pads of row 1's right side
    weights[1, config.backbone.num_image_tokens + 2] = 7.0  # a prompt position: no label, no weight
    with torch.no_grad():
        plain = model.joint_forward(batch.observation, targets, with_occupancy=False)
        ones = model.joint_forward(batch.observation, dataclasses.replace(targets, label_weights_BL=torch.ones_like(weights)),
                                   with_occupancy=False).text_loss
        weighted = model.joint_forward(batch.observation, dataclasses.replace(targets, label_weights_BL=weights),
                                       with_occupancy=False).text_loss
    n_img = config.backbone.num_image_tokens
    labels = targets.labels_BL[:, n_img + 1:].flatten()
    token_loss = F.cross_entropy(plain.text_logits_BKV[:, :-1].flatten(0, 1).float(), labels,
                                 ignore_index=IGNORE_INDEX, reduction="none")
    w = weights[:, n_img + 1:].flatten() * (labels != IGNORE_INDEX)
    torch.testing.assert_close(weighted, (token_loss * w).sum() / w.sum())
    torch.testing.assert_close(ones, plain.text_loss)
    assert not torch.isclose(weighted, plain.text_loss)


def test_a_stage_task_weighs_its_training_set_and_not_its_validation_set(micro_splits):
    from occvla.models.stage import Stage
    from occvla.train.config import TrainConfig
    from occvla.train.occvla_task import build_occvla_task

    config = TrainConfig(stage=Stage.DRIVING_FINETUNE, cot_action_loss_weight=6.0, text_tasks=(TextTask.COT,))
    task = build_occvla_task(config, None, micro_splits["train"].parent)
    assert task.train_dataset.config.cot_action_loss_weight == 6.0
    assert task.val_dataset.config.cot_action_loss_weight == 1.0
    batch = task.collate([task.train_dataset[0]])
    assert batch.targets.label_weights_BL is not None and batch.targets.label_weights_BL.max() == 6.0
    assert task.collate([task.val_dataset[0]]).targets.label_weights_BL is None
