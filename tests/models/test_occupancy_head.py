"""Occupancy head: query -> latent tiling, logits at both grids, masked cross-entropy, gradients."""

import pytest
import torch
import torch.nn.functional as F

from occvla.constants import NUM_OCC_CLASSES
from occvla.models.occupancy_head import OccLossMask, OccupancyHead, OccupancyHeadConfig, queries_to_latent
from occvla.models.vqvae import SceneDecoder, VQVAEConfig

# The paligemma2-3b-224 text hidden size (Gemma2-2B), used for the full-size parameter count.
PALIGEMMA2_3B_HIDDEN = 2304


def _tiny_head(loss_mask=OccLossMask.CAMERA, class_weights=None, hidden=32) -> OccupancyHead:
    vq = VQVAEConfig.tiny()
    cfg = OccupancyHeadConfig.for_vqvae(
        vq, hidden, patch_size=5, loss_mask=loss_mask, class_weights=class_weights
    )
    return OccupancyHead(cfg, SceneDecoder(vq))


def test_query_patches_tile_the_latent_row_major():
    qx, qy, p, f = 2, 3, 2, 2
    # value = 1000*q + 100*px + 10*py + channel
    q = torch.arange(qx * qy).view(-1, 1, 1, 1)
    px = torch.arange(p).view(1, -1, 1, 1)
    py = torch.arange(p).view(1, 1, -1, 1)
    ch = torch.arange(f).view(1, 1, 1, -1)
    patches = (1000 * q + 100 * px + 10 * py + ch).float().reshape(1, qx * qy, p * p * f)
    latent = queries_to_latent(patches, (qx, qy), p, f)
    assert latent.shape == (1, f, qx * p, qy * p)
    for ix in range(qx):
        for iy in range(qy):
            for a in range(p):
                for b in range(p):
                    for c in range(f):
                        expected = 1000 * (ix * qy + iy) + 100 * a + 10 * b + c
                        assert latent[0, c, ix * p + a, iy * p + b].item() == expected


def test_full_size_head_decodes_625_queries_to_occ3d_logits():
    vq = VQVAEConfig.full()
    cfg = OccupancyHeadConfig.for_vqvae(vq, PALIGEMMA2_3B_HIDDEN, patch_size=2)
    torch.manual_seed(0)
    head = OccupancyHead(cfg, SceneDecoder(vq)).eval()
    n_proj = sum(p.numel() for p in head.projector.parameters())
    n_dec = sum(p.numel() for p in head.decoder.parameters())
    print(
        f"\nfull occupancy head ({cfg.num_queries} queries, D={cfg.hidden_size}, p=2): projector {n_proj:,}, decoder {n_dec:,}"
    )
    assert n_proj == PALIGEMMA2_3B_HIDDEN * 2 * 2 * 128 + 2 * 2 * 128
    with torch.no_grad():
        logits = head(torch.randn(1, cfg.num_queries, cfg.hidden_size))
    assert logits.shape == (1, NUM_OCC_CLASSES, 200, 200, 16)


def test_masked_ce_ignores_masked_out_voxels():
    torch.manual_seed(0)
    head = _tiny_head()
    with torch.no_grad():
        logits = head(torch.randn(2, head.config.num_queries, head.config.hidden_size))
    labels = torch.randint(0, NUM_OCC_CLASSES, logits.shape[:1] + logits.shape[2:])
    mask = torch.rand(labels.shape) > 0.7
    loss = head.loss(logits, labels, mask)
    other_labels = torch.where(mask, labels, (labels + 5) % NUM_OCC_CLASSES)
    other_logits = torch.where(mask.unsqueeze(1), logits, torch.randn_like(logits))
    assert torch.equal(head.loss(other_logits, other_labels, mask), loss)
    # and it is the plain mean over the kept voxels
    expected = F.cross_entropy(logits.movedim(1, -1)[mask], labels[mask])
    torch.testing.assert_close(loss, expected)
    # with masking off, the same change does move the loss
    unmasked = _tiny_head(loss_mask=OccLossMask.NONE)
    assert not torch.equal(unmasked.loss(logits, labels, mask), unmasked.loss(logits, other_labels, mask))
    torch.testing.assert_close(unmasked.loss(logits, labels, None), F.cross_entropy(logits, labels))


def test_class_weighted_ce_matches_torch_weighted_mean():
    weights = tuple(float(i % 4 + 1) for i in range(NUM_OCC_CLASSES))
    head = _tiny_head(class_weights=weights)
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(1, NUM_OCC_CLASSES, 100, 100, 8, generator=gen)
    labels = torch.randint(0, NUM_OCC_CLASSES, (1, 100, 100, 8), generator=gen)
    mask = torch.rand(labels.shape, generator=gen) > 0.5
    expected = F.cross_entropy(logits.movedim(1, -1)[mask], labels[mask], weight=torch.tensor(weights))
    torch.testing.assert_close(head.loss(logits, labels, mask), expected)


def test_empty_mask_gives_zero_loss_and_zero_gradient():
    head = _tiny_head()
    hidden = torch.randn(1, head.config.num_queries, head.config.hidden_size, requires_grad=True)
    logits = head(hidden)
    labels = torch.zeros(logits.shape[:1] + logits.shape[2:], dtype=torch.long)
    loss = head.loss(logits, labels, torch.zeros_like(labels, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0
    assert torch.equal(hidden.grad, torch.zeros_like(hidden.grad))


def test_loss_gradient_flows_through_frozen_decoder_into_projector_and_queries():
    torch.manual_seed(0)
    head = _tiny_head()
    head.decoder.requires_grad_(False)  # stage 2: decoder frozen (lr 0) yet in the graph
    hidden = torch.randn(2, head.config.num_queries, head.config.hidden_size, requires_grad=True)
    logits = head(hidden)
    labels = torch.randint(0, NUM_OCC_CLASSES, logits.shape[:1] + logits.shape[2:])
    head.loss(logits, labels, torch.ones_like(labels, dtype=torch.bool)).backward()
    assert head.projector.weight.grad.abs().sum() > 0
    assert hidden.grad.abs().sum() > 0
    assert all(p.grad is None for p in head.decoder.parameters())


def test_mismatched_decoder_or_inputs_are_clear_errors():
    vq = VQVAEConfig.tiny()
    cfg = OccupancyHeadConfig.for_vqvae(VQVAEConfig.full(), 32, patch_size=2)
    with pytest.raises(ValueError, match="does not match the VQ-VAE decoder"):
        OccupancyHead(cfg, SceneDecoder(vq))
    head = _tiny_head()
    with pytest.raises(ValueError, match="hidden states"):
        head(torch.randn(1, head.config.num_queries + 1, head.config.hidden_size))
    logits = torch.randn(1, NUM_OCC_CLASSES, 100, 100, 8)
    with pytest.raises(ValueError, match="needs mask_BXYZ"):
        head.loss(logits, torch.zeros(1, 100, 100, 8, dtype=torch.long), None)
