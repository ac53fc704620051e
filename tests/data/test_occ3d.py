"""The Occ3D loader against the real sample label.

Source: Occ3D-nuScenes, sample token 29796060110c4163b07f06eff4af0753, the sample file published with
the CVPR 2023 3D Occupancy Prediction Challenge (repository CVPR2023-3D-Occupancy-Prediction,
data/29796060110c4163b07f06eff4af0753/labels.npz); derived from nuScenes (CC BY-NC-SA 4.0).
Expected numbers are from shared/data/README.md.
"""

import shutil

import numpy as np
import pytest

from occvla.constants import NUM_OCC_CLASSES, OCC_GRID_SHAPE
from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_occ3d_label, load_scene_split

README_HISTOGRAM = [169, 82, 0, 974, 1749, 0, 83, 0, 0, 0, 0, 8433, 0, 2610, 1007, 5286, 18699, 600908]


@pytest.fixture()
def sample_label_path(shared_dir):
    return shared_dir / "data" / "occ3d-sample" / "labels.npz"


def test_real_sample_label_has_the_published_shapes_classes_and_masks(sample_label_path):
    label = load_occ3d_label(sample_label_path)
    assert label.semantics_XYZ.shape == OCC_GRID_SHAPE and label.semantics_XYZ.dtype == np.uint8
    assert label.mask_lidar_XYZ.shape == OCC_GRID_SHAPE and label.mask_lidar_XYZ.dtype == bool
    assert label.mask_camera_XYZ.shape == OCC_GRID_SHAPE and label.mask_camera_XYZ.dtype == bool
    histogram = np.bincount(label.semantics_XYZ.ravel(), minlength=NUM_OCC_CLASSES)
    assert histogram.tolist() == README_HISTOGRAM
    assert int(label.mask_lidar_XYZ.sum()) == 56_601
    assert int(label.mask_camera_XYZ.sum()) == 43_355
    assert not np.any(label.mask_camera_XYZ & ~label.mask_lidar_XYZ)  # camera mask lies inside lidar mask
    camera_only = load_occ3d_label(sample_label_path, keys=("semantics", "mask_camera"))
    assert camera_only.mask_lidar_XYZ is None and int(camera_only.mask_camera_XYZ.sum()) == 43_355


def _write_npz(path, **arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def test_missing_label_names_the_file(tmp_path):
    with pytest.raises(DataFormatError, match="labels.npz: Occ3D label file is missing"):
        load_occ3d_label(tmp_path / "scene-x" / "tok" / "labels.npz")


def test_truncated_label_is_a_clear_error(tmp_path, sample_label_path):
    data = sample_label_path.read_bytes()
    bad = tmp_path / "labels.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match=r"labels.npz: Occ3D label is not a readable npz"):
        load_occ3d_label(bad)


def test_wrong_shape_dtype_key_and_values_are_named(tmp_path):
    good = np.zeros(OCC_GRID_SHAPE, np.uint8)
    cases = {
        "shape": ({"semantics": np.zeros((200, 200, 8), np.uint8), "mask_lidar": good, "mask_camera": good},
                  r"'semantics' has shape \(200, 200, 8\)"),
        "dtype": ({"semantics": good, "mask_lidar": good.astype(np.int64), "mask_camera": good},
                  r"'mask_lidar' has dtype int64"),
        "key": ({"semantics": good, "mask_lidar": good}, r"no key 'mask_camera'"),
        "class": ({"semantics": good + 18, "mask_lidar": good, "mask_camera": good}, r"class id 18"),
        "mask": ({"semantics": good, "mask_lidar": good, "mask_camera": good + 2}, r"'mask_camera' holds value 2"),
    }
    for name, (arrays, message) in cases.items():
        path = tmp_path / name / "labels.npz"
        _write_npz(path, **arrays)
        with pytest.raises(DataFormatError, match=message):
            load_occ3d_label(path)


def test_scene_split_reads_occ3d_annotations(tmp_path, sample_label_path):
    (tmp_path / "annotations.json").write_text('{"train_split": ["scene-0001"], "val_split": ["scene-0002"]}')
    assert load_scene_split(tmp_path, "val") == ["scene-0002"]
    (tmp_path / "annotations.json").write_text('{"train_split": "scene-0001"}')
    with pytest.raises(DataFormatError, match="'train_split' must be a list"):
        load_scene_split(tmp_path, "train")
    shutil.rmtree(tmp_path)
    with pytest.raises(DataFormatError, match="annotations file is missing"):
        load_scene_split(tmp_path, "train")
