"""The occupancy stream (paper §3.2, eq. 1): learnable BEV queries that go through every Gemma2 decoder
layer with that layer's own norms, projections and MLP, and at each layer cross-attend to the image
tokens' keys/values of the same layer.

Shape legend: B batch, Q occupancy queries (qx * qy, row-major), D text hidden size, H attention heads,
Hk key/value heads (GQA), N image tokens (views x tokens per view), L a text length, hd head dim.

The image K/V are read from the Hugging Face cache of the ordinary text forward (DynamicCache holds
every layer's rotated keys and values; during training they still carry the autograd graph). So one
function serves training and "occupancy from the prefill cache at inference", and text/image tokens
never see the queries: the text path is the stock forward, untouched.

RoPE: cached keys are rotated by their absolute position p. Queries are rotated at the position of the
first image token p0, so a query-key score depends only on the key's offset inside the image block,
never on how much padding precedes it (left- and right-padded rows give the same occupancy).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from transformers.cache_utils import Cache
from transformers.models.gemma2.modeling_gemma2 import eager_attention_forward, rotate_half

from occvla.constants import OCC_RANGE_MAX_M, OCC_RANGE_MIN_M
from occvla.models.config import OccupancyStreamConfig

KV_BHND = tuple[torch.Tensor, torch.Tensor]


def bev_positional_encoding(query_grid: tuple[int, int], dim: int, temperature: float) -> torch.Tensor:
    """(Q, D) fixed 2D sinusoidal encoding of each query cell's BEV centre (DETR-style, x in the first
    half of the channels, y in the second). Coordinates are normalised over the Occ3D range to [0, 2pi]."""
    if dim % 4:
        raise ValueError(f"BEV positional encoding needs a hidden size divisible by 4, got {dim}")
    qx, qy = query_grid
    centres = []
    for n, lo, hi in (
        (qx, OCC_RANGE_MIN_M[0], OCC_RANGE_MAX_M[0]),
        (qy, OCC_RANGE_MIN_M[1], OCC_RANGE_MAX_M[1]),
    ):
        metres = lo + (torch.arange(n, dtype=torch.float64) + 0.5) * (hi - lo) / n
        centres.append((metres - lo) / (hi - lo) * 2 * math.pi)
    cx, cy = torch.meshgrid(centres[0], centres[1], indexing="ij")  # row-major: q = ix * qy + iy
    half = dim // 2
    freqs = temperature ** (torch.arange(half // 2, dtype=torch.float64) * 2 / half)
    parts = []
    for c in (cx.reshape(-1), cy.reshape(-1)):
        angles = c[:, None] / freqs[None, :]
        parts.append(torch.cat([angles.sin(), angles.cos()], dim=-1))
    return torch.cat(parts, dim=-1).float()


def first_image_index(input_ids_BL: torch.Tensor, image_token_id: int) -> torch.Tensor:
    """(B,) index of each row's first image placeholder (the image block is contiguous by layout)."""
    is_image_BL = input_ids_BL == image_token_id
    return is_image_BL.int().argmax(dim=1)


def image_kv_from_cache(cache: Cache, image_start_B: torch.Tensor, num_image_tokens: int) -> list[KV_BHND]:
    """Per layer, the image tokens' (rotated) keys and values, each (B, Hk, N, hd), gathered at
    `image_start_B + [0, N)`. Works on a training forward's cache and on generate's prefill cache."""
    out = []
    offsets_N = torch.arange(num_image_tokens, device=image_start_B.device)
    for layer_idx, layer in enumerate(cache.layers):
        keys, values = layer.keys, layer.values
        if keys is None or keys.shape[-2] != cache.get_seq_length(layer_idx):
            # A sliding-window layer keeps only its last window - 1 tokens: the image K/V would be gone.
            raise ValueError(
                f"cache layer {layer_idx} no longer holds the whole sequence (sliding window exceeded); "
                "the occupancy stream needs every image token's K/V"
            )
        b, hk, _, hd = keys.shape
        index = (image_start_B[:, None] + offsets_N[None, :]).to(keys.device)
        index_BHND = index[:, None, :, None].expand(b, hk, num_image_tokens, hd)
        out.append((keys.gather(2, index_BHND), values.gather(2, index_BHND)))
    return out


class OccupancyStream(nn.Module):
    """Owns only the queries; the layers it runs through are the backbone's (passed in at call time)."""

    def __init__(self, config: OccupancyStreamConfig, query_grid: tuple[int, int], hidden_size: int) -> None:
        super().__init__()
        self.config = config
        num_queries = query_grid[0] * query_grid[1]
        self.queries_QD = nn.Parameter(torch.randn(num_queries, hidden_size) * config.query_init_std)
        # Fixed, recomputable: not a parameter and not saved, so checkpoints hold only what learns.
        self.register_buffer(
            "bev_pe_QD",
            bev_positional_encoding(query_grid, hidden_size, config.pe_temperature),
            persistent=False,
        )

    @property
    def num_queries(self) -> int:
        return self.queries_QD.shape[0]

    def initial_states(self, batch_size: int) -> torch.Tensor:
        """(B, Q, D) stream input: learnable queries plus their BEV positional encoding."""
        h_QD = self.queries_QD + self.bev_pe_QD.to(self.queries_QD.dtype)
        return h_QD.unsqueeze(0).expand(batch_size, -1, -1)

    def forward(
        self, language_model: nn.Module, image_kv: list[KV_BHND], rope_position_B: torch.Tensor
    ) -> torch.Tensor:
        """Run the queries through every decoder layer of `language_model` (a Gemma2Model) against that
        layer's image K/V; returns the final-normed query states (B, Q, D)."""
        layers = language_model.layers
        if len(image_kv) != len(layers):
            raise ValueError(f"image K/V for {len(image_kv)} layers, decoder has {len(layers)}")
        batch = image_kv[0][0].shape[0]
        h_BQD = self.initial_states(batch)
        cos_B1hd, sin_B1hd = language_model.rotary_emb(h_BQD, rope_position_B[:, None])
        for layer, kv in zip(layers, image_kv, strict=True):
            h_BQD = self._layer(layer, h_BQD, kv, cos_B1hd.unsqueeze(1), sin_B1hd.unsqueeze(1))
        return language_model.norm(h_BQD)

    def _layer(
        self, layer: nn.Module, h_BQD: torch.Tensor, kv: KV_BHND, cos: torch.Tensor, sin: torch.Tensor
    ) -> torch.Tensor:
        """Gemma2DecoderLayer.forward with the attention replaced by cross-attention to the image K/V."""
        attn = layer.self_attn
        b, q, _ = h_BQD.shape
        residual = h_BQD
        x_BQD = layer.input_layernorm(h_BQD)
        q_BHQd = attn.q_proj(x_BQD).view(b, q, -1, attn.head_dim).transpose(1, 2)
        q_BHQd = q_BHQd * cos + rotate_half(q_BHQd) * sin
        k_BHND, v_BHND = kv
        if self.config.self_attention:
            kq = attn.k_proj(x_BQD).view(b, q, -1, attn.head_dim).transpose(1, 2)
            vq = attn.v_proj(x_BQD).view(b, q, -1, attn.head_dim).transpose(1, 2)
            k_BHND = torch.cat([k_BHND, kq * cos + rotate_half(kq) * sin], dim=2)
            v_BHND = torch.cat([v_BHND, vq], dim=2)
        # Gemma2's own eager kernel: query_pre_attn_scalar scaling, logit soft-capping, GQA repeat.
        out_BQHd, _ = eager_attention_forward(
            attn,
            q_BHQd,
            k_BHND,
            v_BHND,
            None,  # every image token is real and all are visible to every query
            dropout=attn.attention_dropout if self.training else 0.0,
            scaling=attn.scaling,
            softcap=attn.attn_logit_softcapping,
        )
        out_BQD = attn.o_proj(out_BQHd.reshape(b, q, -1))
        h_BQD = residual + layer.post_attention_layernorm(out_BQD)
        residual = h_BQD
        x_BQD = layer.post_feedforward_layernorm(layer.mlp(layer.pre_feedforward_layernorm(h_BQD)))
        return residual + x_BQD
