"""Which model a training run builds: one rule, applied to every OccVLA stage.

  architecture   init_from's own config.json (a stage hand-off keeps its source's model exactly);
                 else the `model_config` file; else the named preset
  vocabulary     fixed by the weights it starts from: init_from's config, or the backbone checkpoint's
                 config.json (the real PaliGemma2 has 257,216 embedding rows for a 257,153-entry
                 tokenizer); only a random-initialised model is sized to its tokenizer
  overrides      the run's occ_loss_weight / use_ego_history (the paper's ablation switches)

A tokenizer is accepted by fixed-vocabulary weights when it is no longer than the embedding and its
pad / bos / eos / <image> ids are the model's; otherwise the error names the config.json that fixes the
vocabulary and both sides. Every such file a run reads is checked: with init_from and backbone_dir both
set the backbone's weights are loaded (then replaced by init_from's), so both. The architecture a
checkpoint holds is read by the checkpoint format's `checkpoint_model_config` (occvla.models.checkpoint).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from occvla.models.backbone import HF_CONFIG_FILE, read_backbone_config
from occvla.models.checkpoint import checkpoint_model_config, resolve_checkpoint
from occvla.models.config import BackboneConfig, OccVLAConfig
from occvla.models.config_io import MODEL_CONFIG_FILE, ModelConfigError, read_model_config, read_occvla_config
from occvla.models.presets import preset
from occvla.models.vqvae_config import VQVAEConfig
from occvla.train.config import TrainConfig


def architecture_of(config: TrainConfig, source: Path | None = None) -> OccVLAConfig:
    """The run's architecture before the vocabulary is settled and the run's overrides applied
    (`source`: init_from already resolved, so its weights are hashed once)."""
    if config.init_from is not None:
        return checkpoint_model_config(source or resolve_checkpoint(Path(config.init_from)))
    if config.model_config is not None:
        return read_occvla_config(Path(config.model_config))
    return preset(config.model_preset)


def backbone_checkpoint_config(directory: Path, like: BackboneConfig) -> BackboneConfig:
    """The BackboneConfig a local Hugging Face PaliGemma2 directory's config.json describes."""
    return read_backbone_config(Path(directory), like.attn_implementation)


def resolve_model_config(config: TrainConfig, tokenizer) -> OccVLAConfig:
    """The OccVLA config a run trains (see the module docstring), checked against its tokenizer."""
    source = None if config.init_from is None else resolve_checkpoint(Path(config.init_from))
    model = architecture_of(config, source)
    if config.backbone_dir is not None:
        directory = Path(config.backbone_dir)
        backbone = model.backbone.with_vocabulary_of(backbone_checkpoint_config(directory, model.backbone))
        backbone.check_tokenizer(tokenizer, f"backbone_dir {directory / HF_CONFIG_FILE}")
        if source is None:
            model = replace(model, backbone=backbone)
    if source is not None:
        model.backbone.check_tokenizer(tokenizer, f"init_from {source / MODEL_CONFIG_FILE}")
    elif config.backbone_dir is None:
        model = model.with_tokenizer(tokenizer)
    return config.model_overrides.apply(model)


def resolve_vqvae_config(config: TrainConfig) -> VQVAEConfig:
    """The scene VQ-VAE a `vqvae` stage trains: init_from's (a VQ-VAE run it fine-tunes), else the
    model_config file's (an OccVLA config's VQ-VAE, or a VQ-VAE config.json), else the preset's."""
    if config.init_from is not None:
        path = resolve_checkpoint(Path(config.init_from)) / MODEL_CONFIG_FILE
        found = read_model_config(path)
        if not isinstance(found, VQVAEConfig):
            raise ModelConfigError(f"{path}: a vqvae run's init_from must be a scene VQ-VAE run (the one it "
                                   f"fine-tunes), this holds a {type(found).__name__}")
        return found
    if config.model_config is None:
        return preset(config.model_preset).vqvae
    found = read_model_config(Path(config.model_config))
    return found.vqvae if isinstance(found, OccVLAConfig) else found
