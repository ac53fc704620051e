import pytest

from occvla.models.checkpoint import CheckpointError
from occvla.models.stage import Stage
from occvla.train.config import TrainConfig, config_to_dict
from occvla.train.metrics_log import METRICS_FILE, MetricsLogger, read_metrics
from occvla.train.resume import check_resume_compatible


def test_resuming_drops_log_lines_after_the_checkpoint_and_a_line_torn_by_the_kill(tmp_path):
    logger = MetricsLogger(tmp_path, enabled=True, start_step=0, tensorboard=False)
    for step in (1, 2, 3):
        logger.log("train", step, {"loss": 1.0 / step})
    logger.log("val", 3, {"loss": 0.5})
    logger.close()
    with (tmp_path / METRICS_FILE).open("a") as f:
        f.write('{"kind": "train", "step": 4, "lo')  # the process died mid-write
    MetricsLogger(tmp_path, enabled=True, start_step=2, tensorboard=False).close()
    assert [(r["kind"], r["step"]) for r in read_metrics(tmp_path)] == [("train", 1), ("train", 2)]


def test_non_finite_values_are_logged_as_strings_not_invalid_json(tmp_path):
    logger = MetricsLogger(tmp_path, enabled=True, start_step=0, tensorboard=False)
    logger.log("train", 1, {"loss": float("nan"), "grad_norm": float("inf")})
    logger.close()
    assert read_metrics(tmp_path) == [{"kind": "train", "step": 1, "loss": "nan", "grad_norm": "inf"}]


@pytest.mark.parametrize(
    "field", ["stage", "model_preset", "global_batch_size", "seed", "occ_loss_weight", "use_ego_history"]
)
def test_resume_refuses_a_checkpoint_from_an_incompatible_run(field, tmp_path):
    saved = config_to_dict(TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE))
    changed = {"stage": Stage.DRIVING_FINETUNE, "model_preset": "small", "global_batch_size": 16, "seed": 1,
               "occ_loss_weight": 0.0, "use_ego_history": False}
    current = TrainConfig(**{"stage": Stage.JOINT_OCC_LANGUAGE, field: changed[field]})
    with pytest.raises(CheckpointError, match=f"written with {field}="):
        check_resume_compatible(saved, current, tmp_path)
    # What may change on resume: e.g. the step budget, logging, the micro-batch split.
    check_resume_compatible(saved, TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, max_steps=500, micro_batch_size=1), tmp_path)
