"""Activation memory and CPU step time of the scene VQ-VAE and the occupancy head.

Memory is measured device-independently as the bytes autograd saves for backward (unique
storages, parameters excluded): that is what a training step holds between forward and backward
on any device, beside weights, gradients and optimizer state. Run:

    .venv/bin/python benchmarks/vqvae_heads_memory.py [--threads N] [--skip-full]
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from occvla.constants import NUM_OCC_CLASSES
from occvla.models.occupancy_head import OccupancyHead, OccupancyHeadConfig
from occvla.models.vqvae import SceneDecoder, SceneVQVAE, VQVAEConfig

PALIGEMMA2_3B_HIDDEN = 2304  # text hidden size of the paper's backbone
MIB = 2**20


class SavedBytes:
    """Sums unique storages that autograd saves for backward, skipping the given parameters."""

    def __init__(self, params):
        self.skip = {p.untyped_storage().data_ptr() for p in params}
        self.storages: dict[int, int] = {}

    def pack(self, t: torch.Tensor):
        storage = t.untyped_storage()
        if storage.data_ptr() not in self.skip:
            self.storages[storage.data_ptr()] = storage.nbytes()
        return t

    @property
    def mib(self) -> float:
        return sum(self.storages.values()) / MIB


def measure(name: str, module: torch.nn.Module, step, bf16: bool) -> None:
    meter = SavedBytes(module.parameters())
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    start = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(meter.pack, lambda t: t), autocast:
        loss = step()
    fwd = time.perf_counter() - start
    loss.backward()
    total = time.perf_counter() - start
    n_params = sum(p.numel() for p in module.parameters())
    print(
        f"{name:<46} {'bf16' if bf16 else 'fp32'}  params {n_params / 1e6:7.2f} M  "
        f"saved-for-backward {meter.mib:8.1f} MiB  fwd {fwd:6.2f} s  fwd+bwd {total:6.2f} s"
    )


def vqvae_step(cfg: VQVAEConfig, batch: int):
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    labels = torch.randint(0, NUM_OCC_CLASSES, (batch, *cfg.grid_xyz))
    return model, lambda: model.compute_loss(labels).total


def head_step(vq: VQVAEConfig, hidden: int, patch: int, batch: int):
    torch.manual_seed(0)
    cfg = OccupancyHeadConfig.for_vqvae(vq, hidden, patch_size=patch)
    head = OccupancyHead(cfg, SceneDecoder(vq))
    head.decoder.requires_grad_(False)  # stage 2: decoder at lr 0 but in the graph
    occ = torch.randn(batch, cfg.num_queries, hidden, requires_grad=True)
    labels = torch.randint(0, NUM_OCC_CLASSES, (batch, *vq.grid_xyz))
    mask = torch.rand(labels.shape) > 0.5
    return head, lambda: head.loss(head(occ), labels, mask)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--skip-full", action="store_true", help="only the tiny grid")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} CPU thread(s), batch {args.batch}")
    configs = [("tiny", VQVAEConfig.tiny(), 5, 256)]
    if not args.skip_full:
        configs.append(("full", VQVAEConfig.full(), 2, PALIGEMMA2_3B_HIDDEN))
    for label, vq, patch, hidden in configs:
        x, y, z = vq.grid_xyz
        logits_mib = args.batch * NUM_OCC_CLASSES * x * y * z * 4 / MIB
        print(
            f"[{label}] grid {vq.grid_xyz}, latent {vq.latent_xy}x{vq.latent_dim}; fp32 logits {logits_mib:.1f} MiB"
        )
        for bf16 in (False, True):
            model, step = vqvae_step(vq, args.batch)
            measure(f"VQ-VAE train step ({label})", model, step, bf16)
            head, step = head_step(vq, hidden, patch, args.batch)
            measure(f"occupancy head fwd+CE ({label}, D={hidden}, p={patch})", head, step, bf16)


if __name__ == "__main__":
    main()
