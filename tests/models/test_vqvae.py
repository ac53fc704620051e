"""Scene VQ-VAE: shapes at the Occ3D grid, overfitting a real label, straight-through gradients.

The real label is the Occ3D-nuScenes sample of nuScenes sample token
29796060110c4163b07f06eff4af0753, published with the CVPR 2023 3D Occupancy Prediction Challenge
(CVPR2023-3D-Occupancy-Prediction, data/29796060110c4163b07f06eff4af0753/labels.npz); derived from
nuScenes, CC BY-NC-SA 4.0. See shared/data/README.md.
"""

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from occvla.constants import NUM_OCC_CLASSES, OCC_FREE_CLASS
from occvla.models.vqvae import (
    SceneDecoder,
    SceneVQVAE,
    VQVAEConfig,
    codebook_perplexity,
    fold_height,
    unfold_height,
)

OCC3D_SAMPLE = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "occ3d-sample" / "labels.npz"


def _real_label_cropped_to(grid_xyz: tuple[int, int, int]) -> torch.Tensor:
    """The real label's centred X/Y window of the tiny grid's size, lowest Z layers (road level)."""
    semantics = np.load(OCC3D_SAMPLE)["semantics"]
    x, y, z = grid_xyz
    x0, y0 = (semantics.shape[0] - x) // 2, (semantics.shape[1] - y) // 2
    return torch.from_numpy(semantics[x0 : x0 + x, y0 : y0 + y, :z].astype(np.int64)).unsqueeze(0)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_full_vqvae_maps_occ3d_grid_to_50x50x128_latent_and_back():
    cfg = VQVAEConfig.full()
    torch.manual_seed(0)
    model = SceneVQVAE(cfg).eval()
    print(
        f"\nfull VQ-VAE parameters: total {_count(model):,} = encoder {_count(model.encoder):,} "
        f"+ codebook {_count(model.quantizer):,} + decoder {_count(model.decoder):,}"
    )
    labels = torch.randint(0, NUM_OCC_CLASSES, (1, 200, 200, 16))
    with torch.no_grad():
        z = model.encode(labels)
        zq, vq_loss, idx = model.quantize(z)
        logits = model.decode(zq)
    assert z.shape == zq.shape == (1, 128, 50, 50)
    assert idx.shape == (1, 50, 50) and idx.dtype == torch.int64
    assert 0 <= int(idx.min()) and int(idx.max()) < 512
    assert logits.shape == (1, NUM_OCC_CLASSES, 200, 200, 16)
    assert torch.isfinite(logits).all() and vq_loss.dim() == 0


def test_tiny_vqvae_overfits_one_real_occ3d_label():
    cfg = VQVAEConfig.tiny()
    labels = _real_label_cropped_to(cfg.grid_xyz)
    assert (labels != OCC_FREE_CLASS).any()
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    acc_before = (model.reconstruct(labels) == labels).float().mean().item()
    losses = []
    for _ in range(15):
        out = model.compute_loss(labels)
        opt.zero_grad()
        out.total.backward()
        opt.step()
        losses.append(out)
    first, last = losses[0], losses[-1]
    assert last.total.item() < 0.4 * first.total.item()
    assert last.terms["ce"].item() < 0.3 * first.terms["ce"].item()
    assert last.terms["lovasz"].item() < first.terms["lovasz"].item()
    acc_after = (model.reconstruct(labels) == labels).float().mean().item()
    assert acc_after > acc_before + 0.3


def test_compute_loss_weights_terms_as_configured():
    cfg = VQVAEConfig.tiny()
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    labels = torch.randint(0, NUM_OCC_CLASSES, (1, *cfg.grid_xyz))
    out = model.compute_loss(labels)
    assert set(out.terms) == {"ce", "lovasz", "vq"}
    expected = 10.0 * out.terms["ce"] + 1.0 * out.terms["lovasz"] + 1.0 * out.terms["vq"]
    torch.testing.assert_close(out.total.detach(), expected)


def test_straight_through_gradients_reach_the_encoder():
    cfg = VQVAEConfig.tiny()
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    labels = torch.randint(0, NUM_OCC_CLASSES, (1, *cfg.grid_xyz))
    z = model.encode(labels)
    z.retain_grad()
    zq, _, _ = model.quantize(z)
    zq.retain_grad()
    F.cross_entropy(model.decode(zq), labels).backward()
    # The quantiser passes the decoder's gradient to z unchanged ...
    assert zq.grad.abs().sum() > 0
    torch.testing.assert_close(z.grad, zq.grad)
    # ... into every encoder weight, while the codebook learns only from the VQ loss.
    assert model.encoder.conv_in.weight.grad.abs().sum() > 0
    assert model.quantizer.codebook.weight.grad is None


def test_quantize_picks_nearest_code_and_reports_codebook_plus_commitment_loss():
    cfg = VQVAEConfig(
        grid_xyz=(8, 8, 2), base_channels=8, norm_groups=4, latent_dim=4, codebook_size=3, beta=0.5
    )
    model = SceneVQVAE(cfg)
    codes = torch.tensor([[1.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, 0, -3.0]])
    with torch.no_grad():
        model.quantizer.codebook.weight.copy_(codes)
    idx_true = torch.tensor([[[0, 1], [2, 2]]])  # (B=1, x=2, y=2)
    noise = 0.1 * torch.ones(1, 4, 2, 2)
    z = codes[idx_true].permute(0, 3, 1, 2) + noise
    zq, vq_loss, idx = model.quantize(z)
    assert torch.equal(idx, idx_true)
    torch.testing.assert_close(zq, model.quantizer.lookup(idx))
    # codebook + beta * commitment, both mean squared distances: (1 + 0.5) * 0.1^2
    torch.testing.assert_close(vq_loss, torch.tensor(1.5 * 0.01))


def test_decoder_is_a_standalone_module_that_reloads():
    cfg = VQVAEConfig.tiny()
    torch.manual_seed(0)
    model = SceneVQVAE(cfg)
    fresh = SceneDecoder(cfg)
    fresh.load_state_dict(model.decoder.state_dict())
    latent = torch.randn(2, cfg.latent_dim, *cfg.latent_xy)
    torch.testing.assert_close(fresh(latent), model.decode(latent), rtol=0, atol=0)
    with pytest.raises(ValueError, match="latent"):
        fresh(torch.randn(1, cfg.latent_dim, 5, 5))


def test_height_fold_layout_is_z_major_and_invertible():
    emb = torch.randn(2, 3, 4, 5, 6)  # (B, X, Y, Z, E)
    folded = fold_height(emb)
    assert folded.shape == (2, 5 * 6, 3, 4)
    assert torch.equal(folded[:, 2 * 6 + 1], emb[:, :, :, 2, 1])  # channel z*E + e
    assert torch.equal(unfold_height(folded, grid_z=5), emb.permute(0, 4, 1, 2, 3))


def test_wrong_label_shape_is_a_clear_error():
    model = SceneVQVAE(VQVAEConfig.tiny())
    with pytest.raises(ValueError, match="labels of shape"):
        model.encode(torch.zeros(1, 200, 200, 16, dtype=torch.long))


def test_quantize_distances_stay_fp32_under_bf16_autocast():
    # z.e0 = 10000 and z.e1 = 10000.2 round to the same bf16 value; only fp32 picks e1.
    cfg = VQVAEConfig(grid_xyz=(8, 8, 2), base_channels=8, norm_groups=4, latent_dim=2, codebook_size=2)
    model = SceneVQVAE(cfg)
    with torch.no_grad():
        model.quantizer.codebook.weight.copy_(torch.tensor([[100.0, 0.0], [100.0, 0.5]]))
    z = torch.tensor([100.0, 0.4]).view(1, 2, 1, 1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, _, idx = model.quantize(z)
    assert idx.item() == 1


def test_codebook_perplexity_counts_codes_in_use():
    one_code = torch.zeros(2, 3, 3, dtype=torch.long)
    four_codes = torch.arange(4).view(1, 2, 2)
    assert codebook_perplexity(one_code, 8).item() == pytest.approx(1.0)
    assert codebook_perplexity(four_codes, 8).item() == pytest.approx(4.0)
