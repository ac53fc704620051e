"""The ablation's model switches on TrainConfig (lambda, the planning head's ego history): validated,
saved with the run, applied where the trainer builds the model, and read back by evaluation."""

from __future__ import annotations

import json

import pytest
import torch

from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.eval.trained_model import load_trained_model
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    CheckpointKeyError,
    TrainerState,
    load_model_weights,
    resolve_checkpoint,
)
from occvla.models.config import PlanningMetaSource
from occvla.models.config_io import config_to_json
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.train import checkpoint as ckpt
from occvla.train.config import TrainConfig, config_from_dict, config_to_dict
from occvla.train.distributed import DistInfo
from occvla.train.occvla_task import build_model, build_occvla_task
from occvla.train.stages import resolve_config

CPU = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))


def test_overrides_validated_and_round_trip_through_the_resolved_config():
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, ["occ_loss_weight=0", "use_ego_history=false"])
    assert (config.occ_loss_weight, config.use_ego_history) == (0, False)
    data = config_to_dict(config)
    assert (data["occ_loss_weight"], data["use_ego_history"]) == (0, False)
    assert config_from_dict(json.loads(json.dumps(data))) == config
    default = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE)
    assert (default.occ_loss_weight, default.use_ego_history) == (None, None)
    assert default.model_overrides.apply(preset("tiny")) == preset("tiny")
    with pytest.raises(ValueError, match="occ_loss_weight"):
        TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, occ_loss_weight=-1.0)
    with pytest.raises(ValueError, match="occ_loss_weight"):
        TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, occ_loss_weight=float("nan"))
    with pytest.raises(ValueError, match="use_ego_history"):
        resolve_config("tiny", Stage.PLANNING_HEAD, ["use_ego_history=maybe"])


def _stage2_grads(prepared, weight: float) -> tuple[dict[str, float], dict[str, float]]:
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"occ_loss_weight={weight}", "micro_batch_size=1",
                                                              "global_batch_size=1"])
    torch.manual_seed(0)
    task = build_occvla_task(config, CPU, prepared)
    assert task.model.config.occ_loss_weight == weight
    batch = task.collate([task.train_dataset[0]])
    out = task.loss_fn(task.model, batch)
    out.total.backward()
    # The occupancy stream runs after the text forward on its K/V: its queries and the projector get
    # gradient from L_occ only.
    occ_grad = {n: float(p.grad.abs().sum()) for n, p in task.model.named_parameters()
                if n.startswith(("stream.", "occ_head.")) and p.grad is not None}
    return occ_grad, {"total": float(out.total.detach()), "text": float(out.terms["text"]), "occ": float(out.terms["occ"])}


def test_stage2_with_lambda_zero_has_no_occupancy_gradient(micro_prepared):
    grads_on, terms_on = _stage2_grads(micro_prepared, 1.0)
    assert grads_on and max(grads_on.values()) > 0  # the check below can fail
    grads_off, terms_off = _stage2_grads(micro_prepared, 0.0)
    assert grads_off.keys() == grads_on.keys()
    assert all(v == 0.0 for v in grads_off.values()), {k: v for k, v in grads_off.items() if v}
    # The occupancy term is still computed and logged; it just carries weight 0 in the total.
    assert terms_off["occ"] > 0 and terms_off["total"] == pytest.approx(terms_off["text"], abs=0)
    assert terms_on["total"] == pytest.approx(terms_on["text"] + terms_on["occ"], rel=1e-6)


def test_use_ego_history_false_makes_the_planning_head_ignore_history(micro_prepared):
    tokenizer = load_tokenizer(micro_prepared / "train" / TOKENIZER_DIRNAME)
    config = resolve_config("tiny", Stage.PLANNING_HEAD, ["use_ego_history=false"])
    model, _ = build_model(config, tokenizer)
    assert model.config.planning.use_ego_history is False
    with_history, _ = build_model(resolve_config("tiny", Stage.PLANNING_HEAD), tokenizer)
    assert with_history.config.planning.use_ego_history is True
    b, d, h = 3, model.config.planning.visual_dim, model.config.planning.history_steps
    g = torch.Generator().manual_seed(0)
    args = (torch.tensor([0, 1, 2]), torch.tensor([0, 1, 2]), torch.randn(b, 2, generator=g), torch.randn(b, d, generator=g))
    hist_a, hist_b = torch.randn(b, h, 2, generator=g) * 5, torch.randn(b, h, 2, generator=g) * 5
    valid = torch.ones(b, h, dtype=torch.bool)
    model.eval(), with_history.eval()  # no visual dropout: equal inputs give equal plans
    with torch.no_grad():
        assert torch.equal(model.planning_head(*args, hist_a, valid), model.planning_head(*args, hist_b, valid))
        assert not torch.allclose(with_history.planning_head(*args, hist_a, valid),
                                  with_history.planning_head(*args, hist_b, valid))


def _save(run_dir, model, config: TrainConfig, model_config=None) -> None:
    state = TrainerState(step=1, samples_seen=1, world_size=1, schedule={}, config=config_to_dict(config))
    ckpt.save_checkpoint(run_dir / CHECKPOINTS_DIR, model, torch.optim.SGD(model.parameters(), lr=0.0),
                         state, keep_last=1, model_config_json=config_to_json(model_config or model.config))


def test_eval_reloads_an_overridden_checkpoint_strictly_and_stage3_may_flip_history(micro_prepared, tmp_path):
    tokenizer = load_tokenizer(micro_prepared / "train" / TOKENIZER_DIRNAME)
    stage2 = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, ["occ_loss_weight=0"])
    torch.manual_seed(0)
    _save(tmp_path / "s2", build_model(stage2, tokenizer)[0], stage2)
    # Stage 3 without history from a stage-2 run with it: a fresh head of the narrower width, the rest
    # loaded strictly from stage 2.
    stage3 = resolve_config("tiny", Stage.PLANNING_HEAD, ["use_ego_history=false", f"init_from={tmp_path / 's2'}"])
    model, saved_config = build_model(stage3, tokenizer)
    source = load_model_weights(resolve_checkpoint(tmp_path / "s2"))
    for name, tensor in model.state_dict().items():
        if name in source and not name.startswith("planning_head."):
            assert torch.equal(tensor, source[name]), name
    # The checkpoint records the inference config (stage 3's ground-truth wiring is training-only).
    assert saved_config.planning_meta_source is PlanningMetaSource.PREDICTED
    assert model.config.planning_meta_source is PlanningMetaSource.GROUND_TRUTH
    _save(tmp_path / "s3", model, stage3, saved_config)

    trained = load_trained_model(tmp_path / "s3", split_dir=micro_prepared / "train")
    assert trained.config.planning.use_ego_history is False
    # Stage 3 did not override lambda: its model is its stage-2 source's (config.json), lambda 0 included.
    assert trained.config.occ_loss_weight == 0.0
    for name, tensor in model.state_dict().items():
        assert torch.equal(trained.model.state_dict()[name], tensor), name
    # Without the read-back the preset's head (with history) would not fit the saved weights.
    plain = preset("tiny").with_tokenizer(tokenizer)
    from occvla.models.checkpoint import load_state_strict
    from occvla.models.occvla import OccVLA

    with pytest.raises(CheckpointKeyError, match="planning_head"):
        load_state_strict(OccVLA(plain), load_model_weights(trained.checkpoint), source="s3")
