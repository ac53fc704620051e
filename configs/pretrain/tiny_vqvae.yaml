# Pretraining the synthetic world's "OccWorld": the tiny preset's scene VQ-VAE on the occupancy of the
# same large synthetic world, validated (reconstruction mIoU) every 100 steps; the VQ-VAE run directory
# is what `--set vqvae_from=DIR` accepts. Batch and step budget: configs/pretrain/README.md.
# Run: benchmarks/pretrain_base.sh (or occvla train --config configs/pretrain/tiny_vqvae.yaml --data PREP --out RUN --resume)
stage: vqvae
model_preset: tiny
global_batch_size: 4
micro_batch_size: 4
max_steps: 1500  # resumed from 500 (see README.md here: the schedule was recomputed at step 500)
seed: 0
optim:
  lr: 0.001
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  grad_clip_norm: 1.0
  warmup_steps: 50
  min_lr_ratio: 0.1
  group_lr_scale: []
parallel:
  strategy: ddp
  bf16_autocast: true
  activation_checkpointing: true
  find_unused_parameters: false
log_every: 10
val_every: 100
val_batches: 16
checkpoint_every: 100
keep_last: 2
num_workers: 0
occ_mask: camera
model_config: null
backbone_dir: null
init_from: null
vqvae_from: null
meta_action_source: predicted
plan_cache_batch_size: 4
text_tasks: []
text_task_repeats: []
max_text_length: null
