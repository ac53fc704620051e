# Phase 2 of the synthetic world's "PaliGemma": phase 1 (tiny_vlm.yaml) exported as a PaliGemma2 directory,
# trained 400 steps on the same world's chains of thought alone (global batch 8) with their History and
# Meta action lines weighted 10 times in the text loss (cot_action_loss_weight). Why: phase 1 learnt those
# lines as their class prior and never read the prompt's past action; the two variants tried on the
# mixture did not learn the copy (configs/pretrain/README.md). benchmarks/pretrain_base.sh runs it with
# --set backbone_dir=<phase 1's export>.
stage: '1'
model_preset: tiny
global_batch_size: 8
micro_batch_size: 2
max_steps: 400
seed: 1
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
log_every: 10
val_every: 100
val_batches: 8
checkpoint_every: 100
keep_last: 2
num_workers: 0
occ_mask: camera
model_config: configs/pretrain/tiny_vlm_model.json
backbone_dir: null
init_from: null
vqvae_from: null
meta_action_source: predicted
plan_cache_batch_size: 4
text_tasks:
- cot
text_task_repeats: []
max_text_length: null
cot_action_loss_weight: 10.0
