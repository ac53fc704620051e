"""Configuration of the OccVLA network: backbone, occupancy stream, adapters, and the whole model.

Every config is frozen and validated when built (ValueError naming the field and what is allowed).
The heads' configs (VQ-VAE, occupancy head, planning head) are engineer D's and are composed here.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from transformers import Gemma2Config, PaliGemmaConfig, SiglipVisionConfig

from occvla.config_validation import (
    check_bool_fields,
    fraction,
    int_in_range,
    non_negative_number,
    positive_int,
    positive_number,
    require_enum,
)
from occvla.constants import NUM_VIEWS
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.planning_head_config import PlanningHeadConfig
from occvla.models.vqvae_config import VQVAEConfig

# The PaliGemma processor's placeholder for one image token.
IMAGE_TOKEN = "<image>"


class AttentionImpl(enum.Enum):
    """Attention kernels that honour Gemma2's attention-logit soft-capping (SDPA silently drops it)."""

    EAGER = "eager"
    FLEX = "flex_attention"


class AdapterKind(enum.Enum):
    NONE = "none"  # fine-tune nothing inside the decoder layers
    BOTTLENECK = "bottleneck"  # Houlsby/Pfeiffer bottleneck adapters at the residual connections (paper)
    LORA = "lora"  # LoRA on the attention/MLP projections through peft


class PlanningMetaSource(enum.Enum):
    """Which meta action the planning head is conditioned on while it trains (stage 3)."""

    PREDICTED = "predicted"  # the trained VLM's greedy prediction (the paper's choice)
    GROUND_TRUTH = "ground_truth"  # the batch's labels


class TokenizerLike(Protocol):
    pad_token_id: int | None
    bos_token_id: int | None
    eos_token_id: int | None

    def __len__(self) -> int: ...

    def convert_tokens_to_ids(self, token: str) -> int: ...


@dataclass(frozen=True)
class BackboneConfig:
    """PaliGemma2 = SigLIP vision tower + linear projector + Gemma2 decoder. Defaults are the 3B-224 shapes."""

    # Vocabulary: a checkpoint's (`with_vocabulary_of`), or sized to the tokenizer for random init (`with_tokenizer`)
    vocab_size: int = 257216
    image_token_id: int = 257152
    pad_token_id: int = 0
    bos_token_id: int = 2
    eos_token_id: int = 1
    # Gemma2 text decoder
    text_hidden_size: int = 2304
    text_intermediate_size: int = 9216
    text_num_layers: int = 26
    text_num_heads: int = 8
    text_num_kv_heads: int = 4
    text_head_dim: int = 256
    query_pre_attn_scalar: int = 256  # Gemma2 scales queries by this ** -0.5, not head_dim ** -0.5
    sliding_window: int = 4096  # every other layer is local; the image tokens must fit inside it
    attn_logit_softcapping: float = 50.0
    final_logit_softcapping: float = 30.0
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    max_position_embeddings: int = 8192
    hidden_activation: str = "gelu_pytorch_tanh"
    # SigLIP vision tower
    vision_hidden_size: int = 1152
    vision_intermediate_size: int = 4304
    vision_num_layers: int = 27
    vision_num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224
    # Each sample is NUM_VIEWS images, i.e. NUM_VIEWS * tokens_per_view image placeholders.
    num_views: int = NUM_VIEWS
    attn_implementation: AttentionImpl = AttentionImpl.EAGER

    def __post_init__(self) -> None:
        owner = "BackboneConfig"
        for name in ("vocab_size", "text_hidden_size", "text_intermediate_size", "text_num_layers", "text_num_heads",
                     "text_num_kv_heads", "text_head_dim", "query_pre_attn_scalar", "sliding_window",
                     "max_position_embeddings", "vision_hidden_size", "vision_intermediate_size",
                     "vision_num_layers", "vision_num_heads", "patch_size", "image_size", "num_views"):
            positive_int(owner, name, getattr(self, name))
        for name in ("image_token_id", "pad_token_id", "bos_token_id", "eos_token_id"):  # ids below vocab_size
            int_in_range(owner, name, getattr(self, name), 0, self.vocab_size - 1)
        if self.text_num_heads % self.text_num_kv_heads:
            raise ValueError(
                f"{owner}.text_num_kv_heads={self.text_num_kv_heads} must divide text_num_heads={self.text_num_heads} (GQA)"
            )
        if self.vision_hidden_size % self.vision_num_heads:
            raise ValueError(
                f"{owner}.vision_num_heads={self.vision_num_heads} must divide vision_hidden_size={self.vision_hidden_size}"
            )
        if self.image_size % self.patch_size:
            raise ValueError(f"{owner}.patch_size={self.patch_size} must divide image_size={self.image_size}")
        for name in ("attn_logit_softcapping", "final_logit_softcapping", "rms_norm_eps", "rope_theta"):
            positive_number(owner, name, getattr(self, name))
        require_enum(owner, "attn_implementation", self.attn_implementation, AttentionImpl)
        # The occupancy queries attend to every image token of a layer; on Gemma2's local layers that is
        # only the same computation as the dense joint sequence if all image tokens lie in one window.
        if self.num_image_tokens >= self.sliding_window:
            raise ValueError(
                f"{owner}.sliding_window={self.sliding_window} must exceed the image token count "
                f"{self.num_image_tokens} ({self.num_views} views x {self.tokens_per_view})"
            )

    @property
    def tokens_per_view(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_image_tokens(self) -> int:
        return self.num_views * self.tokens_per_view

    @property
    def max_sequence_length(self) -> int:
        """The longest training row or prompt (image tokens included) the occupancy stream can serve.

        Hugging Face's cache for Gemma2's local layers keeps only the last `sliding_window - 1`
        tokens; a longer row would drop image K/V the stream must read, so it refuses them."""
        return min(self.max_position_embeddings, self.sliding_window - 1)

    def with_tokenizer(self, tokenizer: TokenizerLike) -> BackboneConfig:
        """The same backbone sized for `tokenizer`'s vocabulary and special ids (needs an "<image>" token).

        Only for a model that starts from random weights: a checkpoint's vocabulary is fixed (the real
        PaliGemma2 embedding has 257,216 rows for a 257,153-entry tokenizer), see `check_tokenizer`."""
        return replace(self, vocab_size=len(tokenizer), **_special_ids(tokenizer))

    def with_vocabulary_of(self, other: BackboneConfig) -> BackboneConfig:
        """This architecture with `other`'s vocabulary size and special token ids (a checkpoint's)."""
        names = ("vocab_size", *_SPECIAL_ID_FIELDS)
        return replace(self, **{name: getattr(other, name) for name in names})

    def check_tokenizer(self, tokenizer: TokenizerLike, where: str) -> None:
        """A tokenizer fits a fixed vocabulary when it is no longer than the embedding (checkpoints pad
        the rows, e.g. to a multiple of 64) and its pad / bos / eos / image ids are the model's."""
        problems = []
        if len(tokenizer) > self.vocab_size:
            problems.append(f"tokenizer has {len(tokenizer)} entries but the model's vocab_size is {self.vocab_size}")
        for name, value in _special_ids(tokenizer).items():
            if value != getattr(self, name):
                problems.append(f"{name}: tokenizer {value} != model {getattr(self, name)}")
        if problems:
            raise ValueError(f"{where}: the tokenizer does not fit the model: " + "; ".join(problems))

    def to_hf_config(self) -> PaliGemmaConfig:
        text = Gemma2Config(
            vocab_size=self.vocab_size,
            hidden_size=self.text_hidden_size,
            intermediate_size=self.text_intermediate_size,
            num_hidden_layers=self.text_num_layers,
            num_attention_heads=self.text_num_heads,
            num_key_value_heads=self.text_num_kv_heads,
            head_dim=self.text_head_dim,
            query_pre_attn_scalar=self.query_pre_attn_scalar,
            sliding_window=self.sliding_window,
            attn_logit_softcapping=self.attn_logit_softcapping,
            final_logit_softcapping=self.final_logit_softcapping,
            rms_norm_eps=self.rms_norm_eps,
            rope_parameters={"rope_type": "default", "rope_theta": self.rope_theta},
            max_position_embeddings=self.max_position_embeddings,
            hidden_activation=self.hidden_activation,
            pad_token_id=self.pad_token_id,
            bos_token_id=self.bos_token_id,
            eos_token_id=self.eos_token_id,
        )
        vision = SiglipVisionConfig(
            hidden_size=self.vision_hidden_size,
            intermediate_size=self.vision_intermediate_size,
            num_hidden_layers=self.vision_num_layers,
            num_attention_heads=self.vision_num_heads,
            patch_size=self.patch_size,
            image_size=self.image_size,
            vision_use_head=False,  # PaliGemma uses the patch tokens, not SigLIP's pooling head
        )
        config = PaliGemmaConfig(
            vision_config=vision,
            text_config=text,
            image_token_id=self.image_token_id,
            projection_dim=self.text_hidden_size,
            hidden_size=self.text_hidden_size,
            vocab_size=self.vocab_size,
            pad_token_id=self.pad_token_id,
            bos_token_id=self.bos_token_id,
            eos_token_id=self.eos_token_id,
        )
        config._attn_implementation = self.attn_implementation.value
        return config

    @classmethod
    def from_hf_config(cls, hf: PaliGemmaConfig, **overrides: Any) -> BackboneConfig:
        """The BackboneConfig of a local checkpoint's config.json (e.g. to check it against a preset)."""
        t, v = hf.text_config, hf.vision_config
        values = dict(
            vocab_size=t.vocab_size,
            image_token_id=hf.image_token_id,
            pad_token_id=t.pad_token_id if t.pad_token_id is not None else cls.pad_token_id,
            bos_token_id=t.bos_token_id if t.bos_token_id is not None else cls.bos_token_id,
            eos_token_id=_first_id(t.eos_token_id, cls.eos_token_id),
            text_hidden_size=t.hidden_size,
            text_intermediate_size=t.intermediate_size,
            text_num_layers=t.num_hidden_layers,
            text_num_heads=t.num_attention_heads,
            text_num_kv_heads=t.num_key_value_heads,
            text_head_dim=t.head_dim,
            query_pre_attn_scalar=t.query_pre_attn_scalar,
            sliding_window=t.sliding_window,
            attn_logit_softcapping=t.attn_logit_softcapping,
            final_logit_softcapping=t.final_logit_softcapping,
            rms_norm_eps=t.rms_norm_eps,
            rope_theta=t.rope_parameters["rope_theta"],
            max_position_embeddings=t.max_position_embeddings,
            hidden_activation=t.hidden_activation,
            vision_hidden_size=v.hidden_size,
            vision_intermediate_size=v.intermediate_size,
            vision_num_layers=v.num_hidden_layers,
            vision_num_heads=v.num_attention_heads,
            patch_size=v.patch_size,
            image_size=v.image_size,
        )
        values.update(overrides)
        return cls(**values)


_SPECIAL_ID_FIELDS = ("pad_token_id", "bos_token_id", "eos_token_id", "image_token_id")


def _special_ids(tokenizer: TokenizerLike) -> dict[str, int]:
    ids = {
        "pad_token_id": tokenizer.pad_token_id,
        "bos_token_id": tokenizer.bos_token_id,
        "eos_token_id": tokenizer.eos_token_id,
        "image_token_id": tokenizer.convert_tokens_to_ids(IMAGE_TOKEN),
    }
    missing = [name for name, value in ids.items() if value is None]
    if missing:
        raise ValueError(f"tokenizer has no {', '.join(missing)} (needs pad, bos, eos and {IMAGE_TOKEN!r})")
    return ids


def _first_id(value: int | list[int] | None, default: int) -> int:
    if value is None:
        return default
    return value[0] if isinstance(value, (list, tuple)) else value


@dataclass(frozen=True)
class OccupancyStreamConfig:
    """The learnable occupancy queries that run through the decoder layers (paper §3.2, eq. 1).

    The query grid and count come from the occupancy head's config (each query fills a patch of the
    latent grid), so they are not repeated here.
    """

    # Paper eq. 1 has the queries read only the image K/V; True also lets them attend to each other.
    self_attention: bool = False
    query_init_std: float = 0.02
    # BEV positional encoding: sinusoids of the query cell centre (metres); the usual transformer base.
    pe_temperature: float = 10000.0

    def __post_init__(self) -> None:
        check_bool_fields(self)
        for name in ("query_init_std", "pe_temperature"):
            positive_number("OccupancyStreamConfig", name, getattr(self, name))


@dataclass(frozen=True)
class AdapterConfig:
    kind: AdapterKind = AdapterKind.BOTTLENECK
    bottleneck_dim: int = 64  # bottleneck adapters: D -> r -> D
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.0
    lora_target_modules: tuple[str, ...] = (
        "q_proj",
        "k_proj",
        "v_proj",
        "o_proj",
        "gate_proj",
        "up_proj",
        "down_proj",
    )

    def __post_init__(self) -> None:
        require_enum("AdapterConfig", "kind", self.kind, AdapterKind)
        for name in ("bottleneck_dim", "lora_rank", "lora_alpha"):
            positive_int("AdapterConfig", name, getattr(self, name))
        fraction("AdapterConfig", "lora_dropout", self.lora_dropout)
        allowed = {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
        if not self.lora_target_modules or not set(self.lora_target_modules) <= allowed:
            raise ValueError(
                f"AdapterConfig.lora_target_modules must be a non-empty subset of {sorted(allowed)}, "
                f"got {self.lora_target_modules!r}"
            )


@dataclass(frozen=True)
class OccVLAConfig:
    backbone: BackboneConfig
    vqvae: VQVAEConfig
    occ_head: OccupancyHeadConfig
    planning: PlanningHeadConfig
    stream: OccupancyStreamConfig = field(default_factory=OccupancyStreamConfig)
    adapters: AdapterConfig = field(default_factory=AdapterConfig)
    occ_loss_weight: float = 1.0  # lambda in L = L_text + lambda * L_occ (paper eq. 3)
    planning_meta_source: PlanningMetaSource = PlanningMetaSource.PREDICTED
    # Stage 1 and 2 also fine-tune SigLIP and its projector. False (the paper: it fine-tunes through
    # adapters "to preserve the original vision-language modeling capabilities") keeps the vision side
    # frozen, so only adapters, queries and the occupancy projector learn; the random-initialised
    # presets set True, since a random SigLIP has nothing to preserve.
    train_vision_tower: bool = False
    # Stage 1 and 2 also train the Gemma2 decoder, embeddings and lm_head (full fine-tuning). False for
    # a pretrained backbone (the paper adapts it); the random-initialised presets set True, since frozen
    # random embeddings and lm_head leave the adapters a fixed random code to write text through.
    train_text_base: bool = False
    max_new_tokens: int = 96  # greedy CoT generation budget in predict()

    def __post_init__(self) -> None:
        owner = "OccVLAConfig"
        for name, cls in (
            ("backbone", BackboneConfig),
            ("vqvae", VQVAEConfig),
            ("occ_head", OccupancyHeadConfig),
            ("planning", PlanningHeadConfig),
            ("stream", OccupancyStreamConfig),
            ("adapters", AdapterConfig),
        ):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(
                    f"{owner}.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}"
                )
        d = self.backbone.text_hidden_size
        if self.occ_head.hidden_size != d:
            raise ValueError(
                f"{owner}.occ_head.hidden_size={self.occ_head.hidden_size} must equal the text hidden size {d}"
            )
        if self.planning.visual_dim != d:
            raise ValueError(
                f"{owner}.planning.visual_dim={self.planning.visual_dim} must equal the text hidden size {d}"
            )
        if (
            self.occ_head.latent_xy != self.vqvae.latent_xy
            or self.occ_head.latent_dim != self.vqvae.latent_dim
        ):
            raise ValueError(
                f"{owner}.occ_head fills a {self.occ_head.latent_xy} x {self.occ_head.latent_dim} latent but the VQ-VAE "
                f"decodes {self.vqvae.latent_xy} x {self.vqvae.latent_dim}"
            )
        if self.occ_head.num_classes != self.vqvae.num_classes:
            raise ValueError(
                f"{owner}.occ_head.num_classes must equal vqvae.num_classes={self.vqvae.num_classes}"
            )
        non_negative_number(owner, "occ_loss_weight", self.occ_loss_weight)
        require_enum(owner, "planning_meta_source", self.planning_meta_source, PlanningMetaSource)
        check_bool_fields(self)
        positive_int(owner, "max_new_tokens", self.max_new_tokens)

    @property
    def grid_xyz(self) -> tuple[int, int, int]:
        return self.vqvae.grid_xyz

    @property
    def num_queries(self) -> int:
        return self.occ_head.num_queries

    def with_tokenizer(self, tokenizer: TokenizerLike) -> OccVLAConfig:
        return replace(self, backbone=self.backbone.with_tokenizer(tokenizer))
