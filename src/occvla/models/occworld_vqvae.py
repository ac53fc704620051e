"""OccWorld's scene VQ-VAE (wzzheng/OccWorld `VAERes2D`, model/VAE/vae_2d_resnet.py) as a SceneVQVAE.

The two are the same network: taming-transformers' 2D Encoder/Decoder on the height-folded class
embedding, which OccWorld's config/train_vqvae.py sizes as base channel 64, ch_mult (1, 2, 4), 2 res
blocks per level in the encoder *and* the decoder, attention after every block of the 50 x 50 level
(attn_resolutions (50,)) and in both mids, GroupNorm(32, eps 1e-6), nearest x2 + 3x3 conv upsampling,
18 classes x 8 ("expansion") per height, z 128 with a 512 x 128 codebook between 1x1 quant /
post-quant convs (use_voxel=False). `VQVAEConfig.full()` is exactly that config. Parameter names:

  OccWorld (VAERes2D.state_dict())            SceneVQVAE
  class_embeds.weight                         decoder.class_embed.weight
  encoder.{conv_in,norm_out,conv_out}         encoder.{conv_in,norm_out,conv_out}
  encoder.down.{i}.block.{j}.*                encoder.levels.{i}.blocks.{j}.*
  encoder.down.{i}.attn.{j}.*                 encoder.levels.{i}.attns.{j}.*
  encoder.down.{i}.downsample.conv            encoder.downsamples.{i}.conv
  {encoder,decoder}.mid.{block_1,attn_1,block_2}  {encoder,decoder}.mid.{block1,attn,block2}
  decoder.{conv_in,norm_out,conv_out}         decoder.{conv_in,norm_out,conv_out}
  decoder.up.{i}.block.{j}.* / .attn.{j}.*    decoder.levels.{L-1-i}.blocks.{j}.* / .attns.{j}.*
  decoder.up.{i}.upsample.conv                decoder.upsamples.{L-1-i}.conv
  ...nin_shortcut                             ...shortcut (the 1x1 conv when channels change)
  ...attn.{q,k,v}                             ...qkv (q, k, v stacked on the output-channel axis)
  vqvae.quant_conv                            encoder.quant_conv
  vqvae.post_quant_conv                       decoder.post_quant_conv
  vqvae.embedding.weight                      quantizer.codebook.weight

OccWorld numbers `decoder.up` by resolution (0 = full size), ours in decoding order, hence L-1-i
(L levels). Not in the weights, and equal in both: the fold (channel z*8 + e), SiLU, the attention
scale C^-0.5, the logits as a dot product with the class embedding. OccWorld's Upsample also pads to
the encoder's skip shapes; that pad is empty for grids divisible by 2^(L-1), the only ones
VQVAEConfig accepts. OccWorld's GroupNorm takes C // 4 groups when C <= 32 (ours: one count for all
levels), so a checkpoint with a level that narrow is refused rather than mis-normalised.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import torch

from occvla.constants import OCC_GRID_SHAPE
from occvla.models.checkpoint import CheckpointKeyError
from occvla.models.vqvae import SceneVQVAE
from occvla.models.vqvae_config import VQVAEConfig

# OccWorld's world model (TransVQVAE) holds its VQ-VAE under `vae.`; its other parts are not the VQ-VAE.
OCCWORLD_VAE_PREFIX = "vae."
OCCWORLD_WORLD_MODEL_PARTS = ("transformer.", "pose_encoder.", "pose_decoder.")
DDP_PREFIX = "module."  # torch DistributedDataParallel's wrapper name
# OccWorld's Normalize(): 32 groups, or C // 4 for C <= 32 channels.
_OCCWORLD_GROUPS = 32
_OCCWORLD_NARROW_GROUP_SIZE = 4

# Whole-name renames, then prefix renames; the rest is the level / part rewriting in `occworld_names`.
_RENAMED = {
    "decoder.class_embed.weight": "class_embeds.weight",
    "quantizer.codebook.weight": "vqvae.embedding.weight",
}
_PREFIXES = (("encoder.quant_conv.", "vqvae.quant_conv."), ("decoder.post_quant_conv.", "vqvae.post_quant_conv."))
_PARTS = (
    (".mid.block1.", ".mid.block_1."),
    (".mid.block2.", ".mid.block_2."),
    (".mid.attn.", ".mid.attn_1."),
    (".blocks.", ".block."),
    (".attns.", ".attn."),
    (".shortcut.", ".nin_shortcut."),
)
_QKV = ".qkv."


def occworld_names(key: str, num_levels: int) -> tuple[str, ...]:
    """The OccWorld parameter name(s) whose tensor(s) make SceneVQVAE's `key` (q, k, v for a qkv)."""
    if key in _RENAMED:
        return (_RENAMED[key],)
    for ours, theirs in _PREFIXES:
        if key.startswith(ours):
            return (theirs + key[len(ours) :],)
    top = num_levels - 1
    name = re.sub(r"^encoder\.levels\.(\d+)\.", r"encoder.down.\1.", key)
    name = re.sub(r"^encoder\.downsamples\.(\d+)\.", r"encoder.down.\1.downsample.", name)
    name = re.sub(r"^decoder\.levels\.(\d+)\.", lambda m: f"decoder.up.{top - int(m[1])}.", name)
    name = re.sub(r"^decoder\.upsamples\.(\d+)\.", lambda m: f"decoder.up.{top - int(m[1])}.upsample.", name)
    for ours, theirs in _PARTS:
        name = name.replace(ours, theirs)
    if _QKV in name:
        return tuple(name.replace(_QKV, f".{part}.") for part in ("q", "k", "v"))
    return (name,)


def unwrap_occworld_state(loaded: object, source: str) -> tuple[dict[str, torch.Tensor], list[str]]:
    """What OccWorld's train.py accepts as `load_from` -> (its VAERes2D state dict, notes).

    A training checkpoint {'state_dict': ..., 'optimizer': ..., ...} or a bare state dict; keys under
    DDP's `module.`; a whole OccWorld world model (TransVQVAE), whose VQ-VAE is its `vae.` part (frozen
    while the world model trains, so it is the VQ-VAE): its transformer / pose parts are left out, and
    the notes say so. Any other top-level key is refused by `vqvae_state_from_occworld`.
    """
    state = loaded["state_dict"] if isinstance(loaded, Mapping) and "state_dict" in loaded else loaded
    if not isinstance(state, Mapping) or not state:
        raise CheckpointKeyError(f"{source}: not a state dict, nor a checkpoint holding one under 'state_dict'")
    not_tensors = sorted(str(k) for k, v in state.items() if not (isinstance(k, str) and isinstance(v, torch.Tensor)))
    if not_tensors:
        raise CheckpointKeyError(f"{source}: state dict entries that are not tensors: {', '.join(not_tensors)}")
    state = dict(state)
    notes: list[str] = []
    if all(k.startswith(DDP_PREFIX) for k in state):
        state = {k[len(DDP_PREFIX) :]: v for k, v in state.items()}
        notes.append(f"stripped the '{DDP_PREFIX}' prefix")
    if any(k.startswith(OCCWORLD_VAE_PREFIX) for k in state):
        dropped = {p: sum(k.startswith(p) for k in state) for p in OCCWORLD_WORLD_MODEL_PARTS}
        kept = {k: v for k, v in state.items() if not k.startswith(OCCWORLD_WORLD_MODEL_PARTS)}
        state = {k.removeprefix(OCCWORLD_VAE_PREFIX): v for k, v in kept.items()}
        if len(state) != len(kept):
            twice = sorted(k for k in kept if k.startswith(OCCWORLD_VAE_PREFIX) and k.removeprefix(OCCWORLD_VAE_PREFIX) in kept)
            raise CheckpointKeyError(f"{source}: keys both with and without '{OCCWORLD_VAE_PREFIX}': {', '.join(twice)}")
        left_out = ", ".join(f"{p}* ({n} tensors)" for p, n in dropped.items() if n)
        took = f"took the world model's '{OCCWORLD_VAE_PREFIX}' part"
        notes.append(took + (f"; left out {left_out}" if left_out else ""))
    return state, notes


def _shape(state: Mapping[str, torch.Tensor], key: str, source: str) -> tuple[int, ...]:
    if key not in state:
        raise CheckpointKeyError(f"{source}: missing keys: {key} (not an OccWorld VAERes2D VQ-VAE state dict)")
    return tuple(state[key].shape)


def _count_indexed(state: Mapping[str, torch.Tensor], pattern: str) -> int:
    """How many consecutive i from 0 have some key starting with pattern.format(i)."""
    n = 0
    while any(k.startswith(pattern.format(n)) for k in state):
        n += 1
    return n


def occworld_vqvae_config(
    state: Mapping[str, torch.Tensor], source: str, grid_xy: tuple[int, int] = OCC_GRID_SHAPE[:2]
) -> VQVAEConfig:
    """The VQVAEConfig of an (unwrapped) OccWorld VAERes2D state dict, read from its shapes.

    Conv weights do not fix the grid's X, Y: `grid_xy` does (Occ3D's 200 x 200, where OccWorld's
    attn_resolutions (50,) puts attention at the lowest level, the only level ours puts it at)."""
    num_classes, embed_dim = _shape(state, "class_embeds.weight", source)
    base, in_channels = _shape(state, "encoder.conv_in.weight", source)[:2]
    num_levels = _count_indexed(state, "encoder.down.{}.block.0.")
    num_blocks = _count_indexed(state, "encoder.down.0.block.{}.")
    if num_levels == 0 or num_blocks == 0:
        raise CheckpointKeyError(f"{source}: missing keys: encoder.down.0.block.0.* (not an OccWorld VAERes2D)")
    level_channels = [_shape(state, f"encoder.down.{i}.block.0.conv1.weight", source)[0] for i in range(num_levels)]
    codebook_size, code_dim = _shape(state, "vqvae.embedding.weight", source)
    z_channels = _shape(state, "encoder.conv_out.weight", source)[0]
    problems = []
    if in_channels % embed_dim:
        problems.append(f"encoder.conv_in takes {in_channels} channels, not a multiple of the class "
                        f"embedding's {embed_dim}")
    if any(ch % base for ch in level_channels):
        problems.append(f"level channels {level_channels} are not multiples of the base channel {base}")
    if z_channels != code_dim:
        problems.append(f"encoder.conv_out gives {z_channels} channels but the codebook's vectors are {code_dim} "
                        "(a double_z / KL encoder, or z_channels != e_dim: our VQVAE has one latent width)")
    groups = {ch: _OCCWORLD_GROUPS if ch > _OCCWORLD_GROUPS else ch // _OCCWORLD_NARROW_GROUP_SIZE
              for ch in level_channels}
    if len(set(groups.values())) != 1:
        problems.append(f"OccWorld normalises these levels with different GroupNorm group counts {groups} "
                        "(C // 4 for C <= 32); our VQVAE uses one count for every level")
    if problems:
        raise CheckpointKeyError(f"{source}: this OccWorld VQ-VAE does not fit our SceneVQVAE: " + "; ".join(problems))
    try:
        return VQVAEConfig(
            grid_xyz=(grid_xy[0], grid_xy[1], in_channels // embed_dim),
            num_classes=num_classes,
            class_embed_dim=embed_dim,
            base_channels=base,
            channel_mults=tuple(ch // base for ch in level_channels),
            num_res_blocks=num_blocks,
            norm_groups=next(iter(groups.values())),
            latent_dim=code_dim,
            codebook_size=codebook_size,
        )  # beta and the loss weights: VQVAEConfig's defaults are OccWorld's (beta 1; CE 10, Lovasz 1, VQ 1)
    except ValueError as exc:
        raise CheckpointKeyError(f"{source}: {exc}") from None


def vqvae_state_from_occworld(
    state: Mapping[str, torch.Tensor], config: VQVAEConfig, source: str
) -> dict[str, torch.Tensor]:
    """SceneVQVAE(config)'s state dict from an unwrapped OccWorld VAERes2D state dict; every OccWorld
    key is used exactly once, and any missing, left-over or wrongly shaped key is refused by name."""
    with torch.device("meta"):  # shapes only: nothing allocated
        expected = SceneVQVAE(config).state_dict()
    num_levels = len(config.channel_mults)
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()
    missing: list[str] = []
    mismatched: list[str] = []
    for key, target in expected.items():
        names = occworld_names(key, num_levels)
        absent = [n for n in names if n not in state]
        used.update(names)
        if absent:
            missing.extend(absent)
            continue
        # q, k, v on the output axis in that order is how SelfAttention2D splits its qkv conv.
        value = torch.cat([state[n] for n in names], dim=0) if len(names) > 1 else state[names[0]]
        if value.shape != target.shape:
            mismatched.append(f"{'+'.join(names)} {tuple(value.shape)} != {key} {tuple(target.shape)}")
            continue
        out[key] = value.detach().to(dtype=target.dtype, device="cpu").contiguous()
    left_over = sorted(set(state) - used)
    if missing or left_over or mismatched:
        kinds = (("missing", sorted(missing)), ("left-over (unmapped)", left_over), ("mismatched", mismatched))
        parts = [f"{kind} keys: {', '.join(keys)}" for kind, keys in kinds if keys]
        raise CheckpointKeyError(f"{source}: OccWorld VQ-VAE -> SceneVQVAE: " + "; ".join(parts))
    return out
