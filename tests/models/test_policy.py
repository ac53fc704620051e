"""OccVLAPolicy: one folder holds weights, config, tokenizer, processor settings and the facts a report
needs; loading it is strict, refuses any corrupt or missing file by name, and reads no other run."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from occvla.data.dataset_options import TextTask
from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.eval.trained_model import load_trained_model, trained_with_occupancy
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_FILE,
    MODEL_FILE,
    TRAINER_FILE,
    CheckpointError,
    CheckpointKeyError,
    TrainerState,
    sha256_of,
)
from occvla.models.config_io import MODEL_CONFIG_FILE, config_to_json
from occvla.models.occvla import OccVLA
from occvla.models.policy import (
    PROCESSOR_FILE,
    OccVLAPolicy,
    ProcessorSettings,
    dataset_config_for,
    training_policy_files,
)
from occvla.models.policy_facts import FACTS_FILE, LineageLink, PolicyFacts
from occvla.models.presets import preset
from occvla.train.checkpoint import save_checkpoint

FACTS = PolicyFacts(stage="3", occ_loss_weight=1.0, occupancy_trained=True,
                    lineage=(LineageLink("2", "/runs/s2/checkpoints/step_00000004"),
                             LineageLink("1", "/runs/s1/checkpoints/step_00000004")))


@pytest.fixture(scope="module")
def tokenizer():
    return build_tiny_tokenizer(["a scene", "go straight", "turn left"], vocab_size=300)


@pytest.fixture(scope="module")
def policy(tokenizer) -> OccVLAPolicy:
    torch.manual_seed(0)
    model = OccVLA(preset("tiny").with_tokenizer(tokenizer))
    with torch.no_grad():  # weights no fresh model of the same seed has
        model.stream.queries_QD.normal_()
    model.attach_tokenizer(tokenizer)
    return OccVLAPolicy(model=model, tokenizer=tokenizer, checkpoint=Path("unsaved"), step=7,
                        train_config={"stage": "3", "init_from": "/runs/s2"}, recorded_facts=FACTS)


@pytest.fixture
def saved(policy, tmp_path) -> Path:
    return policy.save_pretrained(tmp_path / "policy")


def test_save_then_from_pretrained_is_the_same_model_bit_for_bit(policy, saved, tokenizer):
    assert not [p.name for p in saved.parent.iterdir() if p.name.startswith(".tmp-")]
    torch.manual_seed(1)  # a fresh model of another seed: every weight must come from the folder
    loaded = OccVLAPolicy.from_pretrained(saved)
    before, after = policy.model.state_dict(), loaded.model.state_dict()
    assert list(before) == list(after)
    for key in before:
        assert torch.equal(before[key], after[key]), key
    assert loaded.config == policy.config
    assert loaded.tokenizer.get_vocab() == tokenizer.get_vocab()
    assert loaded.processor == policy.processor == ProcessorSettings.of(policy.config)
    assert loaded.facts == FACTS and loaded.facts.stages == ["3", "2", "1"]
    assert (loaded.step, loaded.train_config, loaded.checkpoint) == (7, policy.train_config, saved)
    assert not loaded.model.training
    # The tied lm_head is stored once: under the embedding's name, the alias in the file's metadata.
    stored = load_file(saved / MODEL_FILE)
    assert "backbone.lm_head.weight" in before and "backbone.lm_head.weight" not in stored
    assert len(stored) == len(before) - 1


def test_processor_settings_are_the_data_layout_dataset_config_for_derives(saved, policy):
    recorded = json.loads((saved / PROCESSOR_FILE).read_text())
    bb = policy.config.backbone
    assert recorded == {"image_size": bb.image_size, "image_tokens_per_view": bb.tokens_per_view,
                        "occ_grid_xyz": list(policy.config.grid_xyz), "max_text_length": bb.max_sequence_length}
    data = dataset_config_for(policy.config, (TextTask.COT,))
    assert (data.image_size, data.image_tokens_per_view, tuple(data.occ_grid_xyz), data.max_text_length) == (
        bb.image_size, bb.tokens_per_view, tuple(policy.config.grid_xyz), bb.max_sequence_length)
    assert dataset_config_for(policy.config, (TextTask.QA,), max_text_length=9).max_text_length == 9


@pytest.mark.parametrize("name", [MODEL_FILE, MODEL_CONFIG_FILE, PROCESSOR_FILE, FACTS_FILE, TRAINER_FILE])
def test_a_corrupt_or_missing_file_is_refused_naming_it(saved, name):
    with (saved / name).open("ab") as f:
        f.write(b" ")
    with pytest.raises(CheckpointError, match=rf"corrupt: {name} has \d+ bytes"):
        OccVLAPolicy.from_pretrained(saved)
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=f"incomplete: {name} is missing"):
        OccVLAPolicy.from_pretrained(saved)


def _rewrite(folder: Path, name: str, text: str) -> None:
    """Replace a file and re-sign the manifest, as a consistent but wrong folder would be."""
    (folder / name).write_text(text)
    _resign(folder, name)


def _resign(folder: Path, name: str) -> None:
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    manifest["files"][name] = {"bytes": (folder / name).stat().st_size, "sha256": sha256_of(folder / name)}
    (folder / MANIFEST_FILE).write_text(json.dumps(manifest))


def test_a_well_signed_but_wrong_file_is_refused_naming_it(saved, policy):
    _rewrite(saved, FACTS_FILE, json.dumps({"format": "occvla-facts-v1", "stage": "3"}))
    with pytest.raises(CheckpointError, match=f"{FACTS_FILE}: lacks field 'occ_loss_weight'"):
        OccVLAPolicy.from_pretrained(saved)
    _rewrite(saved, FACTS_FILE, FACTS.to_json())
    wider = dataclasses.replace(ProcessorSettings.of(policy.config), image_size=448)
    _rewrite(saved, PROCESSOR_FILE, wider.to_json())
    with pytest.raises(CheckpointError, match=f"{PROCESSOR_FILE}: the data layout it records does not match"):
        OccVLAPolicy.from_pretrained(saved)
    _rewrite(saved, PROCESSOR_FILE, ProcessorSettings.of(policy.config).to_json())
    OccVLAPolicy.from_pretrained(saved)
    # A weights file of another model: the strict loader names the key (one error family).
    state = policy.model.state_dict()
    extra = {k: v.clone() for k, v in state.items() if k != "backbone.lm_head.weight"}
    extra["stream.stray"] = torch.zeros(1)
    save_file(extra, str(saved / MODEL_FILE))
    _resign(saved, MODEL_FILE)
    with pytest.raises(CheckpointKeyError, match="unexpected keys: stream.stray") as refused:
        OccVLAPolicy.from_pretrained(saved)
    assert isinstance(refused.value, CheckpointError) and isinstance(refused.value, ValueError)


def _stage_run(run: Path, model: OccVLA, stage: str, occ_loss_weight: float, init_from: Path | None) -> Path:
    """A checkpoint as `occvla train --stage <stage>` writes it (weights, config.json, facts at save time)."""
    config = dataclasses.replace(model.config, occ_loss_weight=occ_loss_weight)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
    train_config = {"stage": stage, "init_from": None if init_from is None else str(init_from)}
    state = TrainerState(step=4, samples_seen=8, world_size=1, schedule={}, config=train_config)
    return save_checkpoint(run / CHECKPOINTS_DIR, model, optimizer, state, keep_last=1,
                           model_config_json=config_to_json(config),
                           extra_files=training_policy_files(stage, config, init_from))


@pytest.mark.parametrize("stage2_lambda", [1.0, 0.0])
def test_stage_3_facts_say_occupancy_trained_without_reading_the_stage_2_run(policy, tokenizer, tmp_path,
                                                                               stage2_lambda):
    model = policy.model
    s1 = _stage_run(tmp_path / "s1", model, "1", 1.0, None)
    s2 = _stage_run(tmp_path / "s2", model, "2", stage2_lambda, tmp_path / "s1")
    # Stage 3 overrides lambda to 0: occupancy in its history is stage 2's lambda, not its own.
    s3 = _stage_run(tmp_path / "s3", model, "3", 0.0, tmp_path / "s2")
    tokenizer.save_pretrained(str(tmp_path / "s3" / "tokenizer"))
    shutil.rmtree(tmp_path / "s1")
    shutil.rmtree(tmp_path / "s2")  # nothing of the lineage is left to read
    trained = load_trained_model(tmp_path / "s3")
    assert trained.checkpoint == s3
    assert trained_with_occupancy(trained) is (stage2_lambda > 0)
    assert trained.facts == PolicyFacts(stage="3", occ_loss_weight=0.0, occupancy_trained=stage2_lambda > 0,
                                        lineage=(LineageLink("2", str(s2)), LineageLink("1", str(s1))))


def test_a_checkpoint_without_facts_falls_back_to_the_crawl_along_init_from(policy, tokenizer, tmp_path):
    model = policy.model
    _stage_run(tmp_path / "s2", model, "2", 1.0, None)
    s3 = _stage_run(tmp_path / "s3", model, "3", 0.0, tmp_path / "s2")
    tokenizer.save_pretrained(str(tmp_path / "s3" / "tokenizer"))
    for name in (FACTS_FILE, PROCESSOR_FILE):  # as an occvla from before facts.json wrote it
        (s3 / name).unlink()
        manifest = json.loads((s3 / MANIFEST_FILE).read_text())
        del manifest["files"][name]
        (s3 / MANIFEST_FILE).write_text(json.dumps(manifest))
    trained = load_trained_model(tmp_path / "s3")
    assert trained.recorded_facts is None
    assert trained_with_occupancy(trained) is True and trained.facts.stages == ["3", "2"]
    shutil.rmtree(tmp_path / "s2")
    assert trained_with_occupancy(trained) is None  # the link cannot be followed: unknown, never guessed
