# Pretraining the synthetic world's occupancy stream (issue 24): stage 2 of the tiny preset from the
# pretrained VLM (backbone_dir = its final export) decoding through the pretrained VQ-VAE (vqvae_from),
# so the queries and projector learn where things are before any demo or ablation starts; the base keeps
# only them (experiments/base_stream.py) and stage 2 takes them with --set occ_stream_from=BASE/occupancy_stream.
# Its budget is untuned: 600 steps at global batch 4 is ~3x the demo's stage 2 per query parameter.
# Run: STREAM=1 benchmarks/pretrain_base.sh (which sets backbone_dir and vqvae_from).
stage: '2'
model_preset: tiny
global_batch_size: 4
micro_batch_size: 2
max_steps: 600
seed: 2
optim:
  lr: 0.001
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  grad_clip_norm: 1.0
  warmup_steps: 20
  min_lr_ratio: 0.1
  group_lr_scale: []
parallel:
  strategy: ddp
  bf16_autocast: true
  activation_checkpointing: true
  find_unused_parameters: false
log_every: 10
val_every: 100
val_batches: 8
checkpoint_every: 100
keep_last: 2
num_workers: 0
occ_mask: camera
model_config: null
backbone_dir: null
init_from: null
vqvae_from: null
occ_stream_from: null
meta_action_source: predicted
plan_cache_batch_size: 4
text_tasks:
- cot
text_task_repeats: []
max_text_length: null
cot_action_loss_weight: 10.0
