import math
from pathlib import Path

import pytest

from occvla.data.dataset_options import TextTask
from occvla.models.stage import Stage
from occvla.train.config import (
    OptimConfig,
    ParallelStrategy,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    load_yaml_config,
)
from occvla.train.schedule import lr_factor
from occvla.train.stages import named_config, resolve_config


def test_warmup_is_linear_from_the_first_step_then_cosine_reaches_the_floor_at_the_last_step():
    # warmup 4: factors 1/4, 2/4, 3/4, 4/4 for steps 0..3.
    assert [lr_factor(s, 4, 14, 0.1) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    # After warm-up the cosine spans steps 4..13 (9 intervals): step 4 -> 1, step 13 -> 0.1,
    # and half-way (step 8.5, not a step) would be 0.55; step 13 and beyond stay at the floor.
    assert lr_factor(4, 4, 14, 0.1) == pytest.approx(1.0)
    assert lr_factor(13, 4, 14, 0.1) == pytest.approx(0.1)
    assert lr_factor(20, 4, 14, 0.1) == pytest.approx(0.1)
    expected_step_7 = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 3 / 9))
    assert lr_factor(7, 4, 14, 0.1) == pytest.approx(expected_step_7)


def test_global_batch_is_fixed_and_accumulation_follows_the_process_count():
    config = TrainConfig(stage=Stage.VQVAE, global_batch_size=8, micro_batch_size=2)
    assert [config.accumulation_steps(w) for w in (1, 2, 4)] == [4, 2, 1]
    with pytest.raises(ValueError, match="micro_batch_size x processes"):
        config.accumulation_steps(3)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"global_batch_size": 6, "micro_batch_size": 4}, "global_batch_size"),
        ({"model_preset": "huge"}, "model_preset"),
        ({"occ_mask": "radar"}, "occ_mask"),
        ({"max_steps": 0}, "max_steps"),
    ],
)
def test_invalid_train_config_names_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        TrainConfig(stage=Stage.VQVAE, **changes)


def test_invalid_optim_config_names_the_field():
    with pytest.raises(ValueError, match="OptimConfig.lr"):
        OptimConfig(lr=float("nan"))
    with pytest.raises(ValueError, match="OptimConfig.warmup_steps"):
        OptimConfig(warmup_steps=-1)


def test_config_round_trips_through_a_dict_and_yaml(tmp_path):
    config = named_config("paligemma2-3b-224", Stage.JOINT_OCC_LANGUAGE)
    assert config.parallel.strategy is ParallelStrategy.FSDP2
    assert config_from_dict(config_to_dict(config)) == config
    # YAML written by hand: "1e-3" without a dot is a string to PyYAML and must still load.
    path = tmp_path / "run.yaml"
    path.write_text("stage: vqvae\nmax_steps: 7\noptim:\n  lr: 1e-3\n  group_lr_scale: {planning_head: 2}\n"
                    "parallel:\n  strategy: fsdp2\n")
    loaded = load_yaml_config(path)
    assert loaded.stage is Stage.VQVAE and loaded.max_steps == 7 and loaded.optim.lr == 1e-3
    assert loaded.optim.lr_scale_for("planning_head", 1.0) == 2.0
    assert loaded.parallel.strategy is ParallelStrategy.FSDP2


def test_resolve_config_applies_overrides_and_checks_the_stage(tmp_path):
    config = resolve_config("tiny", Stage.VQVAE, ["max_steps=5", "optim.lr=3e-4"])
    assert config.max_steps == 5 and config.optim.lr == 3e-4
    with pytest.raises(ValueError, match=r"tiny: TrainConfig has unknown field\(s\) \['max_stepz'\] \(allowed: "):
        resolve_config("tiny", Stage.VQVAE, ["max_stepz=5"])
    mixed = resolve_config("tiny", Stage.DRIVING_FINETUNE, ["text_task_repeats={cot: 8}"])
    assert mixed.text_task_repeats == ((TextTask.COT, 8),)
    assert config_from_dict(config_to_dict(mixed)) == mixed
    with pytest.raises(ValueError, match=r"tiny: TrainConfig.text_task_repeats\[0\]\[0\] must be one of 'cot', 'qa'.* got 'plan'"):
        resolve_config("tiny", Stage.DRIVING_FINETUNE, ["text_task_repeats={plan: 2}"])
    with pytest.raises(ValueError, match=r"text_task_repeats\[cot\] must be a positive int"):
        resolve_config("tiny", Stage.DRIVING_FINETUNE, ["text_task_repeats={cot: 0}"])
    with pytest.raises(ValueError, match=r"tiny: TrainConfig.text_task_repeats must be a mapping .* got 'cot'"):
        resolve_config("tiny", Stage.DRIVING_FINETUNE, ["text_task_repeats=cot"])
    path = tmp_path / "s2.yaml"
    path.write_text("stage: '2'\n")
    with pytest.raises(ValueError, match="stage 2 config but --stage vqvae"):
        resolve_config(str(path), Stage.VQVAE)
    unknown = tmp_path / "bad.yaml"
    unknown.write_text("stage: vqvae\noptim: {learning_rate: 1}\n")
    with pytest.raises(ValueError, match=r"bad.yaml.optim: OptimConfig has unknown field\(s\) \['learning_rate'\]"):
        resolve_config(str(unknown), None)


CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_yaml_config_loads_and_names_its_stage(path):
    config = resolve_config(str(path), None)
    stage_tag = path.stem.rsplit("_", 1)[1]
    assert stage_tag == ("vqvae" if config.stage is Stage.VQVAE else f"stage{config.stage.value}")
    assert config.model_preset in path.stem
    # The YAML spells out the named recipe; only the paths to earlier stages' runs are added.
    named = named_config(config.model_preset, config.stage)
    differing = {f for f in named.__dataclass_fields__ if getattr(named, f) != getattr(config, f)}
    assert differing <= {"init_from", "vqvae_from"}, differing


def test_the_shipped_configs_cover_every_stage_for_tiny_and_the_paper_preset():
    assert {p.name for p in CONFIGS} >= {f"{preset}_{s}.yaml" for preset in ("tiny", "paligemma2-3b-224")
                                         for s in ("vqvae", "stage1", "stage2", "stage3")}
