"""A zero-initialised adapter model equals the base model exactly (bottleneck adapters and LoRA), and
the adapters are live (a trained adapter changes text and occupancy)."""

import dataclasses

import pytest
import torch

from occvla.models.adapters import BottleneckAdapter
from occvla.models.config import AdapterConfig, AdapterKind
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny
from occvla.models.stage import Stage
from occvla.models.trainable import ParamKind, configure_stage, param_kind

from ..support.random_batch import random_driving_batch


def _with_adapters(kind: AdapterKind):
    config = dataclasses.replace(tiny(), train_text_base=False)  # the pretrained recipe: only adapters adapt
    return dataclasses.replace(config, adapters=AdapterConfig(kind=kind, bottleneck_dim=16, lora_rank=4))


def _outputs(model, batch):
    with torch.no_grad():
        out = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
    return out.text_logits_BKV, out.query_hidden_BQD


def test_fresh_bottleneck_adapter_is_exactly_the_identity():
    adapter = BottleneckAdapter(32, 4)
    x = torch.randn(3, 5, 32)
    assert torch.equal(adapter(x), x)
    assert torch.equal(adapter.bfloat16()(x.bfloat16()), x.bfloat16())


@pytest.mark.parametrize("kind", [AdapterKind.BOTTLENECK, AdapterKind.LORA])
def test_zero_initialised_adapters_equal_the_base_model_then_train_away_from_it(kind):
    torch.manual_seed(0)
    base = OccVLA(_with_adapters(AdapterKind.NONE)).eval()
    adapted = OccVLA(_with_adapters(kind), backbone=None).eval()
    # Same base weights: the adapted model's non-adapter keys come from the base model.
    base_state = base.state_dict()
    for name, tensor in adapted.state_dict().items():
        source = name.replace(".base_layer.", ".")  # peft renames the wrapped LoRA weights
        if source in base_state:
            tensor.copy_(base_state[source])
    batch = random_driving_batch(base.config, batch_size=2, seed=4)
    text_base, occ_base = _outputs(base, batch)
    text_adapted, occ_adapted = _outputs(adapted, batch)
    assert torch.equal(text_adapted, text_base)
    assert torch.equal(occ_adapted, occ_base)

    plan = configure_stage(adapted, Stage.JOINT_OCC_LANGUAGE)
    adapter_names = [n for n in plan.trainable_names if "adapters." in n or ".lora_" in n]
    assert adapter_names
    assert all(param_kind(n) is not ParamKind.TEXT_BASE for n in plan.trainable_names)
    with torch.no_grad():  # what training does to the zero-initialised half (up / lora_B)
        for name, p in adapted.named_parameters():
            if name.endswith(("up.weight", "lora_B.default.weight")):
                p.normal_(std=0.05)
    text_trained, occ_trained = _outputs(adapted, batch)
    assert not torch.allclose(text_trained, text_base)
    assert not torch.allclose(occ_trained, occ_base)
