"""The dense single-sequence formulation of the joint model: [image + text tokens | occupancy queries] run
as ONE sequence through every decoder layer under `joint_attention_mask`.

This is the paper's figure taken literally and what OccVLA's cross-attention stream must equal; it is
not used for training (it pays (L + Q)^2 attention and re-encodes everything). Tests compare against it
and the benchmark times it as the baseline.

Shape legend: B batch, L text length (image placeholders included), Q queries, D hidden, V vocabulary.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from occvla.models.occupancy_stream import OccupancyStream, first_image_index

from .attention_mask import joint_attention_mask


@dataclass
class DenseJointOutput:
    text_logits_BLV: torch.Tensor
    query_hidden_BQD: torch.Tensor  # final-normed, like OccupancyStream.forward


def dense_joint_forward(
    backbone: nn.Module,
    stream: OccupancyStream,
    input_ids_BL: torch.Tensor,
    pixel_values: torch.Tensor,
    attention_mask_BL: torch.Tensor,
    token_type_ids_BL: torch.Tensor,
    position_ids_BL: torch.Tensor,
) -> DenseJointOutput:
    """`backbone` is the PaliGemmaForConditionalGeneration; queries sit at the first image token's position."""
    paligemma = backbone.model
    lm = paligemma.language_model
    text_cfg = lm.config
    b, length = input_ids_BL.shape
    if length + stream.num_queries > text_cfg.sliding_window:
        raise ValueError("the dense reference needs the whole joint sequence inside one sliding window")
    image_id = paligemma.config.image_token_id
    is_image_BL = input_ids_BL == image_id
    embeds_BLD = paligemma.get_input_embeddings()(input_ids_BL)
    image_features = paligemma.get_image_features(pixel_values).pooler_output.to(embeds_BLD.dtype)
    embeds_BLD = embeds_BLD.masked_scatter(is_image_BL[..., None], image_features)

    queries_BQD = stream.initial_states(b).to(embeds_BLD.dtype)
    h = torch.cat([embeds_BLD, queries_BQD], dim=1)
    start_B = first_image_index(input_ids_BL, image_id)
    query_pos_BQ = position_ids_BL.gather(1, start_B[:, None]).expand(b, stream.num_queries)
    positions = torch.cat([position_ids_BL, query_pos_BQ], dim=1)
    cos_sin = lm.rotary_emb(h, positions)

    allowed = joint_attention_mask(
        attention_mask_BL, token_type_ids_BL, is_image_BL, stream.num_queries, stream.config.self_attention
    )
    additive = torch.zeros(allowed.shape, dtype=h.dtype, device=h.device)
    additive = additive.masked_fill(~allowed, torch.finfo(h.dtype).min)[:, None]
    for layer in lm.layers:
        h = layer(h, attention_mask=additive, position_embeddings=cos_sin, position_ids=positions)
    h = lm.norm(h)

    logits = backbone.lm_head(h[:, :length])
    cap = text_cfg.final_logit_softcapping
    if cap is not None:
        logits = torch.tanh(logits / cap) * cap
    return DenseJointOutput(text_logits_BLV=logits, query_hidden_BQD=h[:, length:])
