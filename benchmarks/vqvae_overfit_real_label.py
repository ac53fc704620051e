"""How fast the tiny scene VQ-VAE learns to reconstruct one real Occ3D label (a capacity check).

The label is the real Occ3D-nuScenes sample (nuScenes sample 29796060110c4163b07f06eff4af0753,
CVPR 2023 3D Occupancy Prediction Challenge; CC BY-NC-SA 4.0, see shared/data/README.md), pooled
to the tiny grid with the data layer's pooling. Prints the loss terms, the reconstruction's Occ3D
mIoU / geometric IoU inside the pooled camera mask, codebook perplexity and step time. Run:

    .venv/bin/python benchmarks/vqvae_overfit_real_label.py [--steps 150] [--lr 1e-3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from occvla.data.occ_pool import pool_mask, pool_semantics
from occvla.metrics.occupancy import OccupancyMetric
from occvla.models.vqvae import SceneVQVAE, VQVAEConfig, codebook_perplexity

SAMPLE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "occ3d-sample" / "labels.npz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--every", type=int, default=25)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--masked", action="store_true", help="train inside the camera mask only")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = VQVAEConfig.tiny()
    raw = np.load(SAMPLE)
    labels = torch.from_numpy(pool_semantics(raw["semantics"], cfg.grid_xyz).astype(np.int64)).unsqueeze(0)
    mask = torch.from_numpy(pool_mask(raw["mask_camera"], cfg.grid_xyz)).unsqueeze(0)
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr)
    print(
        f"tiny VQ-VAE {sum(p.numel() for p in model.parameters()):,} params, grid {cfg.grid_xyz}, lr {args.lr}"
    )
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        out = model.compute_loss(labels, mask if args.masked else None)
        opt.zero_grad()
        out.total.backward()
        opt.step()
        if step % args.every == 0 or step == 1:
            with torch.no_grad():
                _, _, idx = model(labels)
            metric = OccupancyMetric(sync=False)
            metric.update(model.reconstruct(labels), labels, mask)
            res = metric.compute()
            terms = " ".join(f"{k} {v.item():.3f}" for k, v in out.terms.items())
            print(
                f"step {step:4d}  total {out.total.item():7.3f}  {terms}  mIoU {res.miou_pct or 0:5.1f}%  "
                f"IoU {res.geometric_iou_pct or 0:5.1f}%  perplexity {codebook_perplexity(idx, cfg.codebook_size):5.1f}  "
                f"{(time.perf_counter() - start) / step:.2f} s/step"
            )


if __name__ == "__main__":
    main()
