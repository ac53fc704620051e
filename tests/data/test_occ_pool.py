import numpy as np
import pytest

from occvla.constants import OCC_CLASS_NAMES, OCC_FREE_CLASS, OCC_GRID_SHAPE
from occvla.data.occ3d import load_occ3d_label
from occvla.data.occ_pool import pool_mask, pool_semantics

PED = OCC_CLASS_NAMES.index("pedestrian")
CAR = OCC_CLASS_NAMES.index("car")
ROAD = OCC_CLASS_NAMES.index("driveable_surface")
VEG = OCC_CLASS_NAMES.index("vegetation")


def test_a_single_pedestrian_voxel_survives_a_block_of_road_and_free():
    sem = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, np.uint8)
    sem[0:2, 0:2, 0] = ROAD  # 4 road voxels of the 8-voxel block (0, 0, 0) at factor 2
    sem[1, 1, 1] = PED
    sem[2:4, 0:2, 0:2] = VEG  # block (1, 0, 0): only stuff -> the stuff class
    sem[4, 0, 0] = CAR  # block (2, 0, 0): tie car/pedestrian (1 voxel each) -> the lower id, car
    sem[5, 1, 1] = PED
    pooled = pool_semantics(sem, (100, 100, 8))
    assert pooled.shape == (100, 100, 8) and pooled.dtype == np.uint8
    assert pooled[0, 0, 0] == PED
    assert pooled[1, 0, 0] == VEG
    assert pooled[2, 0, 0] == CAR
    assert pooled[3, 0, 0] == OCC_FREE_CLASS


def test_majority_among_object_classes_and_mask_is_any():
    sem = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, np.uint8)
    sem[0:2, 0:2, 0:2] = PED
    sem[0, 0, 0:2] = CAR  # 2 car vs 6 pedestrian
    mask = np.zeros(OCC_GRID_SHAPE, bool)
    mask[3, 3, 3] = True
    assert pool_semantics(sem, (100, 100, 8))[0, 0, 0] == PED
    pooled_mask = pool_mask(mask, (100, 100, 8))
    assert pooled_mask[1, 1, 1] and pooled_mask.sum() == 1


def test_pooling_the_real_sample_keeps_every_class_present(shared_dir):
    # Real Occ3D-nuScenes label (CVPR 2023 occupancy challenge sample, see shared/data/README.md).
    label = load_occ3d_label(shared_dir / "data" / "occ3d-sample" / "labels.npz")
    pooled = pool_semantics(label.semantics_XYZ, (100, 100, 8))
    assert set(np.unique(pooled)) == set(np.unique(label.semantics_XYZ))
    # Every object voxel's block carries an object class (not necessarily the same one).
    x, y, z = np.nonzero(label.semantics_XYZ < ROAD)
    assert np.all(pooled[x // 2, y // 2, z // 2] < ROAD)
    assert pool_mask(label.mask_camera_XYZ, (100, 100, 8)).sum() >= label.mask_camera_XYZ.sum() / 8
    assert pool_semantics(label.semantics_XYZ, OCC_GRID_SHAPE) is label.semantics_XYZ


def test_grid_that_does_not_divide_the_label_is_rejected():
    with pytest.raises(ValueError, match="axis 2 size 5 must divide the label size 16"):
        pool_semantics(np.zeros(OCC_GRID_SHAPE, np.uint8), (100, 100, 5))


def _reference_pool_block(block):
    counts = np.bincount(block.ravel(), minlength=18)
    if counts[:ROAD].max() > 0:
        return int(counts[:ROAD].argmax())
    if counts[ROAD:OCC_FREE_CLASS].max() > 0:
        return ROAD + int(counts[ROAD:OCC_FREE_CLASS].argmax())
    return OCC_FREE_CLASS


def test_vectorised_pooling_matches_a_per_block_reference_on_random_labels():
    rng = np.random.default_rng(0)
    sem = np.full(OCC_GRID_SHAPE, OCC_FREE_CLASS, np.uint8)
    corner = rng.integers(0, 18, size=(24, 20, 16), dtype=np.uint8)
    corner[rng.random(corner.shape) < 0.5] = OCC_FREE_CLASS
    sem[:24, :20, :] = corner
    for grid in [(100, 100, 8), (50, 50, 4), (200, 100, 16)]:
        pooled = pool_semantics(sem, grid)
        f = [a // b for a, b in zip(OCC_GRID_SHAPE, grid, strict=True)]
        for i in range(24 // f[0]):
            for j in range(20 // f[1]):
                for k in range(grid[2]):
                    block = sem[i * f[0]:(i + 1) * f[0], j * f[1]:(j + 1) * f[1], k * f[2]:(k + 1) * f[2]]
                    assert pooled[i, j, k] == _reference_pool_block(block), (grid, i, j, k)
        assert np.all(pooled[24 // f[0]:, :, :] == OCC_FREE_CLASS)
