"""One stage-2 training step of the paper-scale OccVLA on a CUDA GPU (random weights).

  preset paligemma2-3b-224 (PaliGemma2-3B-224 backbone + occupancy stream over 625 queries + VQ-VAE
  decoder to the 200 x 200 x 16 Occ3D grid), batch 1 x 6 views (1536 image tokens), bf16 autocast
  with fp32 master weights, activation checkpointing as the trainer applies it (Gemma2 MLPs and SigLIP
  layers), the stage-2 trainable set and learning-rate groups of `occvla.models.trainable`, AdamW.
  Prints the time of each step (the first includes CUDA/cuBLAS warm-up) and the peak GPU memory.
  Finishes in well under 10 minutes on one 80 GB GPU.

  .venv/bin/python benchmarks/gpu_step.py [--steps 3] [--text-tokens 200]
  .venv/bin/python benchmarks/gpu_step.py --estimate   # no GPU needed: counts and the memory estimate

Without CUDA it prints a clear message and exits with status 2 (it is safe to import anywhere).

Estimate (from parameter and activation counts; `--estimate` prints the counts it rests on):
  static: fp32 weights of all ~3.05 B parameters (12.2 GB) + fp32 gradients and two AdamW moments
  for the stage-2 trainable set (SigLIP + projector + adapters + queries + occupancy projector +
  the lr-0 VQ-VAE decoder, ~0.44 B parameters: ~5.3 GB) ~ 17.5 GB;
  activations at bf16 for ~1750 text-path tokens and 625 queries over 26 layers: eager attention
  probabilities (8 heads x 1750^2, fp32 with soft-capping, a few copies) ~0.3 GB per layer, other
  per-layer tensors ~0.1 GB, the stream's cross-attention ~0.1 GB per layer, the 257k-vocabulary
  logits of the text positions ~0.6 GB, the occupancy decoder at 200 x 200 ~0.3 GB: ~12-14 GB.
  Peak ~30 GB. Step time: ~3.5 x 2 x 3 B x 1750 ~ 37 TFLOP (frozen weights need no weight
  gradients; MLP recomputation adds ~0.6 forward) -> ~0.1-0.3 s at 30-40 % of an H100's bf16 peak,
  realistically 0.3-1 s with eager attention at batch 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# The random batch builder is a test helper (tests/support/, kept out of the occvla package): put the
# repository's tests/ folder on sys.path to import it as `support.random_batch`.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

NO_CUDA_EXIT = 2


def _count(params) -> int:
    return sum(p.numel() for p in params)


def estimate() -> int:
    import torch

    from occvla.models.occvla import OccVLA
    from occvla.models.presets import paligemma2_3b_224
    from occvla.models.stage import Stage
    from occvla.models.trainable import configure_stage

    config = paligemma2_3b_224()
    with torch.device("meta"):
        model = OccVLA(config)
    plan = configure_stage(model, Stage.JOINT_OCC_LANGUAGE)
    total = _count(model.parameters())
    trainable = _count(p for p in model.parameters() if p.requires_grad)
    print(f"paligemma2-3b-224 OccVLA: {total:,} parameters; backbone {_count(model.backbone.parameters()):,}; "
          f"stage-2 trainable (incl. the lr-0 decoder) {trainable:,}")
    for group in plan.groups:
        print(f"  group {group.name}: {_count(group.params):,} parameters, lr scale {group.lr_scale}")
    gb = 1e9
    static = (4 * total + 3 * 4 * trainable) / gb
    print(f"static memory: fp32 weights {4 * total / gb:.1f} GB + fp32 grads and AdamW moments "
          f"{12 * trainable / gb:.1f} GB = {static:.1f} GB (activations: see the module docstring, ~12-14 GB)")
    return 0


def measure_step(config, device, steps: int, text_tokens: int, log=print, autocast_dtype=None) -> dict:
    """Build the model on `device` (random weights), run `steps` stage-2 steps and return
    {"step_s": [...], "peak_allocated_gib", "peak_reserved_gib", "parameters", "trainable",
    "sequence_tokens", "image_tokens", "queries", "losses"}. The first step includes CUDA/cuBLAS
    warm-up. `autocast_dtype` defaults to bf16; float32 turns autocast off. `benchmarks/gpu_check.py`
    calls it (on the CPU at the tiny preset and float32 in its dry run, where peak memory is None: only
    CUDA's allocator reports it)."""
    import torch
    from support.random_batch import random_driving_batch

    from occvla.models.occvla import OccVLA
    from occvla.models.stage import Stage
    from occvla.models.trainable import configure_stage
    from occvla.train.distributed import apply_activation_checkpoint
    from occvla.train.occvla_task import checkpoint_unit_types

    on_cuda = device.type == "cuda"
    dtype = torch.bfloat16 if autocast_dtype is None else autocast_dtype
    sync = torch.cuda.synchronize if on_cuda else (lambda: None)
    t0 = time.perf_counter()
    torch.manual_seed(0)
    with device:  # parameters are created (and randomly initialised) on the device directly
        model = OccVLA(config)
    plan = configure_stage(model, Stage.JOINT_OCC_LANGUAGE)
    apply_activation_checkpoint(model, checkpoint_unit_types())
    model.train()
    optimizer = torch.optim.AdamW(plan.optimizer_groups(lr=1e-4, weight_decay=0.01))
    prompt = text_tokens // 2
    batch = random_driving_batch(config, batch_size=1, prompt_lengths=(prompt,),
                                 target_lengths=(text_tokens - prompt,)).to(device)
    sync()
    parameters = _count(model.parameters())
    trainable = _count(p for g in plan.groups for p in g.params)
    name = torch.cuda.get_device_name() if on_cuda else "cpu"
    log(f"built on {name} in {time.perf_counter() - t0:.1f} s; {parameters:,} parameters, {trainable:,} trainable; "
        f"sequence {batch.targets.input_ids_BL.shape[1]} tokens ({config.backbone.num_image_tokens} image), "
        f"{config.num_queries} occupancy queries, grid {config.grid_xyz}")
    if on_cuda:
        torch.cuda.reset_peak_memory_stats()
    step_s, losses = [], []
    for step in range(steps):
        sync()
        start = time.perf_counter()
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not torch.float32):
            out = model.compute_loss(batch.observation, batch.targets, Stage.JOINT_OCC_LANGUAGE)
        out.total.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        sync()
        step_s.append(time.perf_counter() - start)
        losses.append({k: float(v) for k, v in out.terms.items()})
        terms = ", ".join(f"{k}={v:.3f}" for k, v in losses[-1].items())
        memory = (f"; peak GPU memory {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB allocated, "
                  f"{torch.cuda.max_memory_reserved() / 2**30:.2f} GiB reserved" if on_cuda else "")
        log(f"step {step + 1}: {step_s[-1]:.3f} s ({terms}){memory}")
    return {
        "step_s": step_s,
        "peak_allocated_gib": torch.cuda.max_memory_allocated() / 2**30 if on_cuda else None,
        "peak_reserved_gib": torch.cuda.max_memory_reserved() / 2**30 if on_cuda else None,
        "parameters": parameters,
        "trainable": trainable,
        "sequence_tokens": int(batch.targets.input_ids_BL.shape[1]),
        "image_tokens": config.backbone.num_image_tokens,
        "queries": config.num_queries,
        "losses": losses,
    }


def gpu_step(steps: int, text_tokens: int) -> int:
    import torch

    from occvla.models.presets import paligemma2_3b_224

    measure_step(paligemma2_3b_224(), torch.device("cuda"), steps, text_tokens)
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--text-tokens", type=int, default=200, help="prompt + target tokens after the images")
    parser.add_argument("--estimate", action="store_true", help="print parameter counts and the memory estimate")
    args = parser.parse_args()
    if args.estimate:
        return estimate()
    import torch

    if not torch.cuda.is_available():
        print("gpu_step.py: needs a CUDA GPU (torch.cuda.is_available() is False); run with --estimate for "
              "the parameter counts and memory estimate instead", file=sys.stderr)
        return NO_CUDA_EXIT
    return gpu_step(args.steps, args.text_tokens)


if __name__ == "__main__":
    sys.exit(main())
