# Stage 2: L = L_text + lambda * L_occ; set init_from (stage-1 run) and vqvae_from (stage-0 run).
# Written from occvla.train.stages.named_config('tiny', Stage.JOINT_OCC_LANGUAGE); every field is a
# TrainConfig field (occvla/train/config.py). Run: occvla train --config configs/tiny_stage2.yaml --data DIR --out runs/tiny_stage2
stage: '2'
model_preset: tiny
global_batch_size: 8
micro_batch_size: 2
max_steps: 200
seed: 0
optim:
  lr: 0.001
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  grad_clip_norm: 1.0
  warmup_steps: 10
  min_lr_ratio: 0.1
  group_lr_scale: []
parallel:
  strategy: ddp
  bf16_autocast: true
  activation_checkpointing: true
  find_unused_parameters: false
log_every: 1
val_every: 50
val_batches: 2
checkpoint_every: 50
keep_last: 3
num_workers: 0
occ_mask: camera
model_config: null
backbone_dir: null
init_from: runs/tiny_stage1
vqvae_from: runs/tiny_vqvae
meta_action_source: predicted
plan_cache_batch_size: 4
text_tasks: []
text_task_repeats:
- - cot
  - 8
max_text_length: null
cot_action_loss_weight: 10.0
