"""Activation checkpointing as the trainer applies it on CUDA (Gemma2 MLPs and SigLIP layers
recomputed in backward), checked on the CPU: same loss and same gradients as without it, in stage 2
where the occupancy stream also runs the checkpointed MLPs outside the decoder layers' forward."""

import copy

import torch

from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny
from occvla.models.stage import Stage
from occvla.models.trainable import configure_stage
from occvla.train.distributed import apply_activation_checkpoint
from occvla.train.occvla_task import checkpoint_unit_types

from ..support.random_batch import random_driving_batch
from .runs import one_thread


def _loss_and_grads(model: OccVLA, batch) -> tuple[float, dict[str, torch.Tensor]]:
    out = model.compute_loss(batch.observation, batch.targets, Stage.JOINT_OCC_LANGUAGE)
    out.total.backward()
    # CheckpointWrapper inserts `_checkpoint_wrapped_module.` into parameter names; strip it to compare.
    grads = {n.replace("._checkpoint_wrapped_module", ""): p.grad.clone()
             for n, p in model.named_parameters() if p.grad is not None}
    return float(out.total.detach()), grads


def test_checkpointed_model_gives_the_same_loss_and_gradients():
    torch.manual_seed(0)
    config = tiny()
    plain = OccVLA(config)
    configure_stage(plain, Stage.JOINT_OCC_LANGUAGE)
    wrapped = copy.deepcopy(plain)
    apply_activation_checkpoint(wrapped, checkpoint_unit_types())
    wrapped_names = [n for n, _ in wrapped.named_modules() if n.endswith("_checkpoint_wrapped_module")]
    assert len(wrapped_names) == config.backbone.text_num_layers + config.backbone.vision_num_layers
    batch = random_driving_batch(config, batch_size=1)
    with one_thread():
        loss_a, grads_a = _loss_and_grads(plain, batch)
        loss_b, grads_b = _loss_and_grads(wrapped, batch)
    assert loss_a == loss_b
    assert grads_a.keys() == grads_b.keys() and any(k.startswith("occ_head.projector") for k in grads_a)
    for name in grads_a:
        torch.testing.assert_close(grads_b[name], grads_a[name], rtol=0, atol=1e-6, msg=name)
