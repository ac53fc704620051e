"""The one attention mask of the joint image-text-occupancy sequence, as a pure function.

OccVLA itself never builds this mask (so it lives with the tests, not in the package): its occupancy
stream is a separate cross-attention over the cached image K/V (occvla/models/occupancy_stream.py). The
mask defines what that stream must equal, and the dense single-sequence reference (joint_reference.py,
used by tests and the benchmark) runs it.
"""

from __future__ import annotations

import torch


def joint_attention_mask(
    attention_mask_BL: torch.Tensor,
    token_type_ids_BL: torch.Tensor,
    is_image_BL: torch.Tensor,
    num_queries: int,
    queries_self_attend: bool,
) -> torch.Tensor:
    """Boolean (B, L + Q, L + Q) "row may attend to column" for the sequence [text tokens | Q queries].

    Text rows follow PaliGemma exactly: a real key j is visible to token i if j <= i (causal) or both
    are in the bidirectional prefix (token_type 0: image + prompt). Text rows never see the queries.
    Query rows see every real image token, and each other only if `queries_self_attend` (paper eq. 1:
    no). Padding keys (attention_mask 0) are visible to nobody.

    Worked example: one row, L = 4 = [img, img, prompt, target], types [0, 0, 0, 1], all real, Q = 2,
    no query self-attention (1 = may attend; columns img img prm tgt q0 q1):

        img  1 1 1 0 0 0
        img  1 1 1 0 0 0
        prm  1 1 1 0 0 0
        tgt  1 1 1 1 0 0
        q0   1 1 0 0 0 0
        q1   1 1 0 0 0 0
    """
    b, length = attention_mask_BL.shape
    real_BL = attention_mask_BL.bool()
    prefix_BL = token_type_ids_BL == 0
    idx = torch.arange(length, device=attention_mask_BL.device)
    causal_LL = idx[None, :] <= idx[:, None]
    text_BLL = (causal_LL[None] | (prefix_BL[:, :, None] & prefix_BL[:, None, :])) & real_BL[:, None, :]
    total = length + num_queries
    mask = torch.zeros(b, total, total, dtype=torch.bool, device=attention_mask_BL.device)
    mask[:, :length, :length] = text_BLL
    mask[:, length:, :length] = (is_image_BL & real_BL)[:, None, :]
    if queries_self_attend:
        mask[:, length:, length:] = True
    return mask
