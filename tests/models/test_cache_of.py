"""`cache_of` reads the K/V cache from a Hugging Face output under both field names transformers 5.x has
used: `cache` (5.27, this venv) and `past_key_values` (5.17, the GPU machine's), which OccVLA's stream
and predict() depend on (issue 23: every item of the GPU check failed under 5.17 on `out.cache`)."""

from dataclasses import dataclass

import torch
from transformers.models.paligemma.modeling_paligemma import PaliGemmaCausalLMOutputWithPast
from transformers.utils import ModelOutput

from occvla.models.occvla import cache_of


@dataclass
class OutputWithPastKeyValues(ModelOutput):
    """The layout of transformers 5.17's outputs: the cache is the `past_key_values` field."""

    logits: torch.Tensor | None = None
    past_key_values: object | None = None


def test_the_cache_is_read_from_the_installed_output_class():
    cache = object()
    assert cache_of(PaliGemmaCausalLMOutputWithPast(logits=torch.zeros(1), cache=cache)) is cache


def test_the_cache_is_read_from_an_output_that_names_it_past_key_values():
    cache = object()
    assert cache_of(OutputWithPastKeyValues(logits=torch.zeros(1), past_key_values=cache)) is cache
