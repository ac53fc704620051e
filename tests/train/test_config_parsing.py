"""Configs are parsed by one mechanism (occvla.config_validation.parse_config, pydantic): strict types,
unknown and ill-typed fields named by their dotted path, values written back exactly as given."""

from __future__ import annotations

import json

import pytest

from occvla.config_validation import int_in_range, optional_path, positive_int, positive_number
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.data.prepare_config import PrepareConfig
from occvla.models.presets import ModelPreset, preset
from occvla.models.stage import Stage
from occvla.train.config import TrainConfig, config_from_dict, config_to_dict, set_dotted


def _parsed(*assignments: str, base: dict | None = None) -> TrainConfig:
    data = dict(base or {"stage": "vqvae"})
    for item in assignments:
        set_dotted(data, item)
    return config_from_dict(data, where="run.yaml")


@pytest.mark.parametrize(("assignment", "message"), [
    ("max_steps=2.0", "run.yaml: TrainConfig.max_steps must be an int, got 2.0"),
    ("max_steps=true", "run.yaml: TrainConfig.max_steps must be an int, got True"),
    ("seed='3'", "run.yaml: TrainConfig.seed must be an int, got '3'"),
    ("parallel.bf16_autocast=1", "run.yaml.parallel: ParallelConfig.bf16_autocast must be true or false, got 1"),
    ("use_ego_history=maybe", "run.yaml: TrainConfig.use_ego_history must be true or false, got 'maybe'"),
    ("optim.lr=fast", "run.yaml.optim: OptimConfig.lr must be a number, got 'fast'"),
    ("optim.betas=[0.9]", "run.yaml.optim: OptimConfig.betas[1] is missing, got [0.9]"),
    ("parallel.strategy=zero3", "run.yaml.parallel: ParallelConfig.strategy must be one of 'ddp', 'fsdp2', got 'zero3'"),
    ("occ_mask=radar", "run.yaml: TrainConfig.occ_mask must be one of 'camera', 'lidar', 'none', got 'radar'"),
    ("model_preset=huge", "TrainConfig.model_preset must be one of 'tiny', 'small', 'paligemma2-3b-224', 'tiny-224', 'tiny-p8', got 'huge'"),
    ("text_tasks=[cot,plan]", "run.yaml: TrainConfig.text_tasks[1] must be one of 'cot', 'qa'"),
    ("stage=4", "run.yaml: TrainConfig.stage must be one of 'vqvae', '1', '2', '3', got 4"),
    ("optim.sub.lr=1", "run.yaml.optim: OptimConfig has unknown field(s) ['sub']"),
    ("parallel=3", "run.yaml: TrainConfig.parallel must be a mapping, got 3"),
    ("init_from=''", "run.yaml: TrainConfig.init_from must be a path (a non-empty string) or null, got ''"),
])
def test_a_bad_field_is_named_by_its_path(assignment, message):
    with pytest.raises(ValueError) as info:
        _parsed(assignment)
    assert message in str(info.value)


def test_every_problem_is_reported_at_once():
    with pytest.raises(ValueError) as info:
        _parsed("max_stepz=1", "optim.lr=fast")
    assert "TrainConfig has unknown field(s) ['max_stepz']" in str(info.value)
    assert "OptimConfig.lr must be a number" in str(info.value)


def test_values_are_kept_as_written_so_the_resolved_config_is_byte_identical():
    config = _parsed("occ_loss_weight=0", "optim.lr=1", "optim.eps=1e-8", "optim.group_lr_scale={head: 2}")
    assert config.occ_loss_weight == 0 and isinstance(config.occ_loss_weight, int)  # as the old parser kept it
    assert config.optim.lr == 1 and isinstance(config.optim.lr, int)
    assert config.optim.eps == 1e-8  # PyYAML's string "1e-8" is the number it spells
    assert config.optim.group_lr_scale == (("head", 2.0),) and isinstance(config.optim.group_lr_scale[0][1], float)
    data = config_to_dict(config)
    assert json.dumps(data) == json.dumps(config_to_dict(config_from_dict(json.loads(json.dumps(data)))))


def test_enums_are_the_only_spelling_and_values_are_taken_for_their_members():
    config = TrainConfig(stage=Stage.DRIVING_FINETUNE, model_preset="small", occ_mask="lidar",
                         text_tasks=("cot", TextTask.QA), text_task_repeats=(("cot", 3),))
    assert config.model_preset is ModelPreset.SMALL and config.model_preset == "small"
    assert config.occ_mask is OccMaskMode.LIDAR
    assert config.text_tasks == (TextTask.COT, TextTask.QA) and config.text_task_repeats == ((TextTask.COT, 3),)
    assert config_to_dict(config)["text_tasks"] == ["cot", "qa"] and config_to_dict(config)["occ_mask"] == "lidar"
    assert config_from_dict(config_to_dict(config)) == config
    assert ModelPreset("tiny") is ModelPreset.TINY and ModelPreset.TINY in tuple(ModelPreset)
    assert preset(ModelPreset.TINY) == preset("tiny")
    with pytest.raises(ValueError, match="unknown model preset 'huge'; allowed: tiny, small, paligemma2-3b-224"):
        preset("huge")


def test_the_shared_validators_name_owner_and_field():
    with pytest.raises(ValueError, match=r"A\.n must be a positive int, got True"):
        positive_int("A", "n", True)
    with pytest.raises(ValueError, match=r"A\.x must be a positive number, got inf"):
        positive_number("A", "x", float("inf"))
    with pytest.raises(ValueError, match=r"A\.k must be an int in \[1, 6\], got 7"):
        int_in_range("A", "k", 7, 1, 6)
    with pytest.raises(ValueError, match=r"A\.p must be a path \(a non-empty string\) or null, got 3"):
        optional_path("A", "p", 3)
    with pytest.raises(ValueError, match=r"PrepareConfig\.workers must be a positive int, got 0"):
        PrepareConfig(workers=0)
    with pytest.raises(ValueError, match=r"PrepareConfig\.skip_bad must be true or false, got 'yes'"):
        PrepareConfig(skip_bad="yes")
