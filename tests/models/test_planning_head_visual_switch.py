"""The planning head's visual switch (`PlanningHeadConfig.use_visual`): off, no parameter reads the
pooled visual vector and the plan does not move with it; a config.json written before the switch
existed reads as on, the model it was written for; a resumed run compares configs by what they mean."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from occvla.constants import HISTORY_STEPS
from occvla.models.checkpoint import CheckpointError
from occvla.models.config_io import (
    MODEL_CONFIG_FILE,
    ModelConfigError,
    config_from_dict,
    config_to_dict,
    read_occvla_config,
)
from occvla.models.planning_head import PlanningHead, PlanningHeadConfig, ego_input_width, visual_input_width
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.train.config import ModelOverrides, TrainConfig
from occvla.train.resume import check_same_architecture

REPO = Path(__file__).resolve().parents[2]
# An OccVLA config.json committed before use_visual existed (the shipped base's occupancy stream).
OLD_CONFIG = REPO / "base" / "tiny-synthetic" / "occupancy_stream" / "checkpoints" / "step_00000600" / MODEL_CONFIG_FILE


def _inputs(b: int, d: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return dict(meta_velocity_B=torch.tensor([0, 1, 2])[:b], meta_direction_B=torch.tensor([0, 3, 5])[:b],
                velocity_B2=5 * torch.rand(b, 2, generator=g), visual_BD=torch.randn(b, d, generator=g),
                ego_history_BH2=torch.randn(b, HISTORY_STEPS, 2, generator=g),
                history_valid_BH=torch.ones(b, HISTORY_STEPS, dtype=torch.bool))


def test_without_the_visual_input_no_parameter_reads_it_and_the_plan_ignores_it():
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=64, use_visual=False))
    cfg = head.config
    assert visual_input_width(cfg) == 0
    assert head.mlp[0].in_features == cfg.velocity_embed_dim + cfg.direction_embed_dim + ego_input_width(cfg)
    assert not any(name.startswith("visual_") for name in head.state_dict())
    assert all(64 not in p.shape for p in head.parameters())  # no tensor is as wide as the visual vector
    inputs = _inputs(3, 64, seed=1)
    for mode in (head.train, head.eval):  # dropout on (training) or off: there is no visual branch for it
        mode()
        plan = head(**inputs)
        other = {**inputs, "visual_BD": 1e4 * torch.randn(3, 64)}
        assert torch.equal(head(**other), plan)
    # The gradient of the plan reaches no visual tensor: the visual vector is not part of the graph.
    visual = inputs["visual_BD"].clone().requires_grad_(True)
    head(**{**inputs, "visual_BD": visual}).sum().backward()
    assert visual.grad is None
    with pytest.raises(ValueError, match=r"visual_BD must be \(B, 64\)"):  # its shape still fixes the batch
        head(**{**inputs, "visual_BD": torch.zeros(3, 63)})


def test_with_the_visual_input_the_plan_moves_with_it():
    torch.manual_seed(0)
    head = PlanningHead(PlanningHeadConfig(visual_dim=64)).eval()
    assert head.config.use_visual and head.visual_norm.normalized_shape == (64,)
    inputs = _inputs(3, 64, seed=1)
    assert not torch.allclose(head(**inputs), head(**{**inputs, "visual_BD": torch.randn(3, 64)}))


def test_use_visual_is_validated():
    with pytest.raises(ValueError, match="PlanningHeadConfig.use_visual must be true or false, got 0"):
        PlanningHeadConfig(visual_dim=8, use_visual=0)


def test_a_config_json_from_before_the_switch_reads_as_the_head_with_the_visual_vector():
    old = json.loads(OLD_CONFIG.read_text())
    assert "use_visual" not in old["planning"]  # the fixture really is of the old format
    config = read_occvla_config(OLD_CONFIG)
    assert config.planning.use_visual is True
    # It builds the head it was written for: the first layer as wide as before the switch.
    head = PlanningHead(config.planning)
    assert head.mlp[0].in_features == 16 + 16 + config.planning.visual_dim + ego_input_width(config.planning)
    assert "use_visual" not in old["planning"]  # reading filled a copy, not the caller's tree
    # Written again, the field is there; off round-trips; the rest of the file stays strict.
    assert config_to_dict(config)["planning"]["use_visual"] is True
    off = replace(config, planning=replace(config.planning, use_visual=False))
    assert config_from_dict(config_to_dict(off), "off").planning.use_visual is False
    del old["planning"]["hidden_dim"]
    with pytest.raises(ModelConfigError, match=r"planning: PlanningHeadConfig has missing field\(s\) \[.hidden_dim.\]"):
        config_from_dict(old, "old without hidden_dim")


def test_resuming_an_old_checkpoint_compares_what_its_config_means(tmp_path):
    (tmp_path / MODEL_CONFIG_FILE).write_text(OLD_CONFIG.read_text())
    config = read_occvla_config(OLD_CONFIG)
    check_same_architecture(tmp_path, config)  # the old file means use_visual=True: the same model
    flipped = replace(config, planning=replace(config.planning, use_visual=False))
    with pytest.raises(CheckpointError, match="differing: planning"):
        check_same_architecture(tmp_path, flipped)


def test_the_run_switch_reaches_the_model_config_and_an_old_trainer_dict_means_the_preset():
    model = preset("tiny")
    assert TrainConfig(stage=Stage.PLANNING_HEAD, use_visual=False).model_overrides.apply(model).planning.use_visual is False
    assert TrainConfig(stage=Stage.PLANNING_HEAD).model_overrides.apply(model).planning.use_visual is True
    assert ModelOverrides.from_train_dict({"stage": "3", "use_ego_history": False}, "trainer.json").use_visual is None
    with pytest.raises(ValueError, match="trainer.json: TrainConfig.use_visual must be true, false or null"):
        ModelOverrides.from_train_dict({"use_visual": "no"}, "trainer.json")
