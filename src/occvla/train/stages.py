"""The named stage configs and the one place that turns a TrainConfig into a StageTask.

`named_config(preset, stage)` gives the default training recipe for a model preset and stage;
YAML files in `configs/` spell the same fields out. `build_task` picks the task builder by stage
(a plain branch, so each builder can be jumped to).
"""

from __future__ import annotations

from pathlib import Path

from occvla.models.stage import Stage
from occvla.train.config import (
    OptimConfig,
    ParallelConfig,
    ParallelStrategy,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    read_yaml_mapping,
    set_dotted,
)
from occvla.train.distributed import DistInfo
from occvla.train.occvla_task import build_occvla_task
from occvla.train.task import StageTask
from occvla.train.vqvae_task import build_vqvae_task

# Peak learning rates per stage. The VQ-VAE and the planning MLP train from scratch (OccWorld
# uses 1e-3 for its VAE); the VLM stages fine-tune a pretrained backbone through adapters (the
# paper preset; the random-initialised ones use _RANDOM_INIT_TEXT_LR).
_STAGE_LR = {
    Stage.VQVAE: 1e-3,
    Stage.DRIVING_FINETUNE: 1e-4,
    Stage.JOINT_OCC_LANGUAGE: 1e-4,
    Stage.PLANNING_HEAD: 1e-3,
}
# The random-initialised presets (tiny, small) learn text from scratch: the fine-tuning rate barely
# moves them, and with one CoT beside ~8 questions per frame they learned the answers but began every
# CoT with the commonest answer. Measured on the demo world (2-core CPU, 200 stage-1 steps): text loss
# 6.3 -> 3.4 and no parsable CoT at 3e-3 with the text base frozen; 6.3 -> 0.94 and every CoT parsable
# with the text base trained, 1e-3 and the CoT listed 8 times.
_RANDOM_INIT_TEXT_LR = 1e-3
_RANDOM_INIT_COT_REPEATS = 8
# ...and, under the plain token mean, learned the CoT's History and Meta action lines (~12 of ~80 tokens)
# as their class prior: one meta action for every frame, the prompt's past action never read. Weighting
# them 10 times taught the copy (synthetic world, 400 CoT-only steps from the base: History copy
# 52 -> 81 %, 1 -> 2 distinct actions; configs/pretrain/README.md).
_RANDOM_INIT_COT_ACTION_WEIGHT = 10.0
_TEXT_STAGES = (Stage.DRIVING_FINETUNE, Stage.JOINT_OCC_LANGUAGE)
_STAGE_STEPS = {Stage.VQVAE: 300, Stage.DRIVING_FINETUNE: 200, Stage.JOINT_OCC_LANGUAGE: 200, Stage.PLANNING_HEAD: 200}
# The 3 B model: micro-batch 1 (6 views = 1536 image tokens), sharded, longer schedule.
_PAPER_PRESET = "paligemma2-3b-224"
_PAPER_GLOBAL_BATCH = 16
_PAPER_STEPS = 5000
_PAPER_WORKERS = 4
# The paper's stage 1 fine-tunes "using the dataset sampled from OmniDrive": OmniDrive-nuScenes'
# descriptions, VQA and conversations (prepare --omnidrive), not our template mixture.
_PAPER_STAGE1_TASKS = ("omni_desc", "omni_vqa", "omni_conv")


def named_config(model_preset: str, stage: Stage) -> TrainConfig:
    lr = _STAGE_LR[stage]
    if model_preset == _PAPER_PRESET and stage is not Stage.VQVAE:
        return TrainConfig(
            stage=stage,
            model_preset=model_preset,
            global_batch_size=_PAPER_GLOBAL_BATCH,
            micro_batch_size=1,
            max_steps=_PAPER_STEPS,
            optim=OptimConfig(lr=lr, warmup_steps=100),
            parallel=ParallelConfig(strategy=ParallelStrategy.FSDP2),
            val_every=500,
            checkpoint_every=500,
            # A GPU step is short next to decoding 6 JPEGs per frame: load in worker processes.
            num_workers=_PAPER_WORKERS,
            text_tasks=_PAPER_STAGE1_TASKS if stage is Stage.DRIVING_FINETUNE else (),
        )
    text_stage = stage in _TEXT_STAGES
    return TrainConfig(
        stage=stage,
        model_preset=model_preset,
        global_batch_size=8,
        micro_batch_size=2,
        max_steps=_STAGE_STEPS[stage],
        optim=OptimConfig(lr=_RANDOM_INIT_TEXT_LR if text_stage else lr, warmup_steps=10),
        val_every=50,
        checkpoint_every=50,
        text_task_repeats=(("cot", _RANDOM_INIT_COT_REPEATS),) if text_stage else (),
        cot_action_loss_weight=_RANDOM_INIT_COT_ACTION_WEIGHT if text_stage else 1.0,
    )


def resolve_config(config_arg: str, stage: Stage | None, overrides: list[str] = ()) -> TrainConfig:
    """`--config` is a model preset name or a YAML file; `--stage` fills or must agree with it;
    `--set key=value` overrides (dotted for nested fields) are applied last and validated."""
    path = Path(config_arg)
    if path.suffix in (".yaml", ".yml") or path.is_file():
        data = read_yaml_mapping(path)
        if "stage" not in data:
            if stage is None:
                raise ValueError(f"{path} names no stage: pass --stage")
            data["stage"] = stage.value
        elif stage is not None and Stage.parse(str(data["stage"])) is not stage:
            raise ValueError(f"{path} is a stage {data['stage']} config but --stage {stage.value} was given")
    else:
        if stage is None:
            raise ValueError("--stage is required with a preset name")
        data = config_to_dict(named_config(config_arg, stage))
    for item in overrides:
        set_dotted(data, item)
    return config_from_dict(data, where=str(config_arg))


def build_task(config: TrainConfig, info: DistInfo, data: Path) -> StageTask:
    if config.stage is Stage.VQVAE:
        return build_vqvae_task(config, info, Path(data))
    return build_occvla_task(config, info, Path(data))

