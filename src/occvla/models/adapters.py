"""Parameter-efficient fine-tuning of the Gemma2 decoder: bottleneck adapters at the residual connections
(the paper's choice, after AdapterHub) or LoRA through peft.

Shape legend: B batch, S any sequence (tokens or occupancy queries), D text hidden size, R bottleneck.

Bottleneck adapters are attached with forward hooks on each layer's post-attention and post-feedforward
norms, i.e. on the sublayer output right before it joins the residual stream (Houlsby placement). The
adapter weights live under OccVLA's own `adapters.` prefix, so the backbone keeps its Hugging Face
parameter names and a stock checkpoint still loads unchanged. Because the hooks sit on the layer's own
modules, the occupancy stream (which calls those modules) is adapted exactly like the text path.
"""

from __future__ import annotations

import torch
from peft import LoraConfig, inject_adapter_in_model
from torch import nn
from torch.nn import functional as F
from torch.utils.hooks import RemovableHandle

from occvla.models.config import AdapterConfig

# The two residual connections of a Gemma2 decoder layer, named after the norm that closes each sublayer.
ADAPTED_NORMS: tuple[tuple[str, str], ...] = (
    ("attn", "post_attention_layernorm"),
    ("mlp", "post_feedforward_layernorm"),
)


class BottleneckAdapter(nn.Module):
    """x + up(gelu(down(x))); the up-projection starts at zero so a fresh adapter is the identity, exactly
    (x + 0 is x bit for bit, in fp32 and bf16)."""

    def __init__(self, hidden_size: int, bottleneck_dim: int) -> None:
        super().__init__()
        self.down = nn.Linear(hidden_size, bottleneck_dim)
        self.up = nn.Linear(bottleneck_dim, hidden_size)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, x_BSD: torch.Tensor) -> torch.Tensor:
        # Functional calls, not self.down(...)/self.up(...): at decode time (one token per step) the
        # module-call overhead is a visible share of an adapter's cost.
        h = F.gelu(F.linear(x_BSD, self.down.weight, self.down.bias), approximate="tanh")
        return x_BSD + F.linear(h, self.up.weight, self.up.bias)


class ResidualAdapters(nn.Module):
    """One adapter per residual connection per decoder layer: keys `layers.<i>.attn|mlp.(down|up).*`."""

    def __init__(self, num_layers: int, hidden_size: int, bottleneck_dim: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            nn.ModuleDict({name: BottleneckAdapter(hidden_size, bottleneck_dim) for name, _ in ADAPTED_NORMS})
            for _ in range(num_layers)
        )
        self._handles: list[RemovableHandle] = []

    def attach(self, decoder_layers: nn.ModuleList) -> None:
        """Hook every adapter onto its layer's norm; idempotent (re-attaching drops the old hooks)."""
        if len(decoder_layers) != len(self.layers):
            raise ValueError(
                f"{len(self.layers)} adapter layers for a decoder of {len(decoder_layers)} layers"
            )
        self.detach()
        for layer, adapters in zip(decoder_layers, self.layers, strict=True):
            for name, norm_name in ADAPTED_NORMS:
                self._handles.append(
                    getattr(layer, norm_name).register_forward_hook(_AdapterHook(adapters[name]))
                )

    def detach(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []


class _AdapterHook:
    """A forward hook that passes the norm's output through the adapter (a class, not a closure, so
    models stay picklable and deep-copyable)."""

    def __init__(self, adapter: BottleneckAdapter) -> None:
        self.adapter = adapter

    def __call__(
        self, module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor
    ) -> torch.Tensor:
        return self.adapter(output)


def inject_lora(language_model: nn.Module, config: AdapterConfig) -> None:
    """Add LoRA (B initialised to zero, so the model is unchanged) to the decoder's projections in place.

    peft renames the wrapped weights (`q_proj.weight` -> `q_proj.base_layer.weight`), so stock weights
    must be loaded before this is called; OccVLA checkpoints are saved after it and load back as they are.
    """
    lora = LoraConfig(
        r=config.lora_rank,
        lora_alpha=config.lora_alpha,
        lora_dropout=config.lora_dropout,
        # Only the decoder layers' projections; a bare name would also match nothing else here, but the
        # pattern states the intent.
        target_modules=r".*layers\.\d+\.(self_attn|mlp)\.(" + "|".join(config.lora_target_modules) + ")",
    )
    inject_adapter_in_model(lora, language_model)


def is_adapter_parameter(name: str) -> bool:
    """True for a parameter name (from OccVLA.named_parameters) that belongs to an adapter or LoRA."""
    return name.startswith("adapters.") or ".lora_" in name
