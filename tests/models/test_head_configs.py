"""Validation of the VQ-VAE, occupancy-head and planning-head configs."""

import pytest

from occvla.config_validation import enum_member
from occvla.models.occupancy_head_config import OccLossMask, OccupancyHeadConfig
from occvla.models.planning_head_config import PlanningHeadConfig
from occvla.models.vqvae_config import VQVAEConfig


def test_full_vqvae_config_gives_occworld_latent():
    cfg = VQVAEConfig.full()
    assert cfg.grid_xyz == (200, 200, 16)
    assert cfg.in_channels == 128
    assert cfg.latent_xy == (50, 50)
    assert (cfg.latent_dim, cfg.codebook_size, cfg.beta) == (128, 512, 1.0)


def test_tiny_vqvae_config_gives_25x25_latent():
    cfg = VQVAEConfig.tiny()
    assert cfg.grid_xyz == (100, 100, 8)
    assert cfg.latent_xy == (25, 25)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"grid_xyz": (202, 200, 16)}, "grid_xyz"),
        ({"channel_mults": ()}, "channel_mults"),
        ({"codebook_size": 0}, "codebook_size"),
        ({"norm_groups": 7}, "norm_groups"),
        ({"beta": -1.0}, "beta"),
    ],
)
def test_vqvae_config_rejects_bad_fields_by_name(kwargs, field):
    with pytest.raises(ValueError, match=field):
        VQVAEConfig(**kwargs)


def test_occupancy_head_config_for_vqvae_tiles_latent():
    cfg = OccupancyHeadConfig.for_vqvae(VQVAEConfig.full(), hidden_size=2304, patch_size=2)
    assert cfg.query_grid == (25, 25) and cfg.num_queries == 625
    assert cfg.latent_xy == (50, 50)
    assert cfg.loss_mask is OccLossMask.CAMERA
    with pytest.raises(ValueError, match="patch_size"):
        OccupancyHeadConfig.for_vqvae(VQVAEConfig.full(), hidden_size=8, patch_size=3)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"query_grid": (5,)}, "query_grid"),
        ({"patch_size": 0}, "patch_size"),
        ({"loss_mask": "camera"}, "loss_mask"),
        ({"class_weights": (1.0,) * 3}, "class_weights"),
    ],
)
def test_occupancy_head_config_rejects_bad_fields_by_name(kwargs, field):
    base = {"hidden_size": 16, "query_grid": (5, 5), "patch_size": 5, "latent_dim": 32}
    with pytest.raises(ValueError, match=field):
        OccupancyHeadConfig(**{**base, **kwargs})


def test_occ_loss_mask_is_read_from_its_value():
    assert enum_member("OccupancyHeadConfig", "loss_mask", "none", OccLossMask) is OccLossMask.NONE
    with pytest.raises(ValueError, match=r"OccupancyHeadConfig\.loss_mask must be one of 'camera', 'none', got 'lidar'"):
        enum_member("OccupancyHeadConfig", "loss_mask", "lidar", OccLossMask)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"visual_dim": 0}, "visual_dim"),
        ({"use_ego_history": 1}, "use_ego_history"),
        ({"position_scale_m": 0.0}, "position_scale_m"),
        ({"acceleration_scale_mps2": -1.0}, "acceleration_scale_mps2"),
        ({"visual_dropout": 1.0}, "visual_dropout"),
        ({"loss": "l1"}, "loss"),  # a Python caller passes the member, PlanningLoss.L1
    ],
)
def test_planning_head_config_rejects_bad_fields_by_name(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PlanningHeadConfig(**{"visual_dim": 16, **kwargs})
