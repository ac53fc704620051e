"""Random DrivingBatches (an Observation + its Targets) of the right shapes and text layout, for model tests and benchmarks (the data
layer builds the real ones). Layout as `occvla.data.tokenizer` writes it:

  training   (right-padded): [<image> x N][<bos> prompt][target <eos>][<pad> ...]
  generation (left-padded):  [<pad> ...][<image> x N][<bos> prompt]
"""

from __future__ import annotations

import torch

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS
from occvla.core.meta_action import NUM_DIRECTION_ACTIONS, NUM_VELOCITY_ACTIONS
from occvla.data.batch import DrivingBatch, Observation, Targets
from occvla.models.config import OccVLAConfig

IGNORE_INDEX = -100  # Hugging Face's label value for "no loss here"


def random_driving_batch(
    config: OccVLAConfig,
    batch_size: int = 2,
    prompt_lengths: tuple[int, ...] | None = None,
    target_lengths: tuple[int, ...] | None = None,
    seed: int = 0,
) -> DrivingBatch:
    """Rows get different prompt/target lengths (default 6 + 2 row, 9 - 3 row words): row 0 has the
    shortest prompt (left-padded for generation), row 1 the shortest text (right-padded for training)."""
    gen = torch.Generator().manual_seed(seed)
    bb = config.backbone
    n_img = bb.num_image_tokens
    prompt_lengths = prompt_lengths or tuple(6 + 2 * i for i in range(batch_size))
    target_lengths = target_lengths or tuple(max(2, 9 - 3 * i) for i in range(batch_size))
    if len(prompt_lengths) != batch_size or len(target_lengths) != batch_size:
        raise ValueError("prompt_lengths and target_lengths need one entry per row")
    specials = {bb.pad_token_id, bb.bos_token_id, bb.eos_token_id, bb.image_token_id}
    first_word = max(specials) + 1  # ordinary words come after the specials

    def words(n: int) -> torch.Tensor:
        return torch.randint(first_word, bb.vocab_size, (n,), generator=gen)

    prompts = [torch.cat([torch.tensor([bb.bos_token_id]), words(n)]) for n in prompt_lengths]
    targets = [torch.cat([words(n), torch.tensor([bb.eos_token_id])]) for n in target_lengths]
    image = torch.full((n_img,), bb.image_token_id)

    length = max(n_img + len(p) + len(t) for p, t in zip(prompts, targets, strict=True))
    input_ids = torch.full((batch_size, length), bb.pad_token_id)
    attention = torch.zeros(batch_size, length, dtype=torch.long)
    token_types = torch.zeros(batch_size, length, dtype=torch.long)
    labels = torch.full((batch_size, length), IGNORE_INDEX)
    p_len = max(n_img + len(p) for p in prompts)
    prompt_ids = torch.full((batch_size, p_len), bb.pad_token_id)
    prompt_mask = torch.zeros(batch_size, p_len, dtype=torch.long)
    for i, (p, t) in enumerate(zip(prompts, targets, strict=True)):
        row = torch.cat([image, p, t])
        input_ids[i, : len(row)] = row
        attention[i, : len(row)] = 1
        token_types[i, n_img + len(p) : len(row)] = 1
        labels[i, n_img + len(p) : len(row)] = t
        prefix = torch.cat([image, p])
        prompt_ids[i, p_len - len(prefix) :] = prefix
        prompt_mask[i, p_len - len(prefix) :] = 1

    x, y, z = config.grid_xyz
    # Drawn in this order (the generator's stream): tests and benchmarks rely on the same values per seed.
    occ_labels = torch.randint(0, config.occ_head.num_classes, (batch_size, x, y, z), generator=gen)
    images = torch.rand(batch_size, bb.num_views, 3, bb.image_size, bb.image_size, generator=gen) * 2 - 1
    occ_mask = torch.rand(batch_size, x, y, z, generator=gen) < 0.7
    ego_history = torch.randn(batch_size, HISTORY_STEPS, 2, generator=gen) * 3
    ego_future = torch.randn(batch_size, FUTURE_STEPS, 2, generator=gen) * 5
    velocity = torch.randn(batch_size, 2, generator=gen) * 4
    acceleration = torch.randn(batch_size, 2, generator=gen)
    meta_velocity = torch.randint(0, NUM_VELOCITY_ACTIONS, (batch_size,), generator=gen)
    meta_direction = torch.randint(0, NUM_DIRECTION_ACTIONS, (batch_size,), generator=gen)
    observation = Observation(
        images_BVCHW=images,
        prompt_ids_BP=prompt_ids,
        prompt_mask_BP=prompt_mask,
        ego_history_BT2=ego_history,
        history_valid_BT=torch.ones(batch_size, HISTORY_STEPS, dtype=torch.bool),
        velocity_B2=velocity,
        acceleration_B2=acceleration,
    )
    targets = Targets(
        occ_labels_BXYZ=occ_labels,
        occ_mask_BXYZ=occ_mask,
        ego_future_BT2=ego_future,
        future_valid_BT=torch.ones(batch_size, FUTURE_STEPS, dtype=torch.bool),
        meta_velocity_B=meta_velocity,
        meta_direction_B=meta_direction,
        meta_action_valid_B=torch.ones(batch_size, dtype=torch.bool),
        input_ids_BL=input_ids,
        attention_mask_BL=attention,
        token_type_ids_BL=token_types,
        labels_BL=labels,
    )
    return DrivingBatch(
        observation=observation,
        targets=targets,
        sample_tokens=[f"random-{seed}-{i}" for i in range(batch_size)],
        prompt_texts=["" for _ in range(batch_size)],
        target_texts=["" for _ in range(batch_size)],
        tasks=["cot" for _ in range(batch_size)],
    )
