"""Occ3D-nuScenes occupancy labels: ``gts/<scene_name>/<sample_token>/labels.npz`` and the
``annotations.json`` scene split.

A label holds ``semantics`` (class ids, 17 = free, unobserved stored as free), ``mask_lidar`` and
``mask_camera`` (0/1), each uint8 of shape (200, 200, 16) in (x, y, z) order (see constants.py).
Shape legend: X, Y, Z the Occ3D grid (200, 200, 16).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.constants import NUM_OCC_CLASSES, OCC_GRID_SHAPE
from occvla.data.errors import DataFormatError
from occvla.data.file_kind import not_a_regular_file
from occvla.data.safe_names import check_name

GTS_DIRNAME = "gts"
LABEL_FILENAME = "labels.npz"
LABEL_KEYS: tuple[str, ...] = ("semantics", "mask_lidar", "mask_camera")
ANNOTATIONS_FILENAME = "annotations.json"
# Occ3D's annotations.json names its scene lists like this (the CVPR 2023 challenge release).
SPLIT_KEYS = {"train": "train_split", "val": "val_split"}


@dataclass(frozen=True)
class Occ3DLabel:
    semantics_XYZ: np.ndarray  # uint8 class ids in [0, 18)
    mask_lidar_XYZ: np.ndarray | None  # bool; None when not loaded
    mask_camera_XYZ: np.ndarray | None  # bool; None when not loaded


def label_path(occ3d_root: Path, scene_name: str, sample_token: str) -> Path:
    return Path(occ3d_root) / GTS_DIRNAME / scene_name / sample_token / LABEL_FILENAME


def load_occ3d_label(path: Path, keys: tuple[str, ...] = LABEL_KEYS) -> Occ3DLabel:
    """Read and validate one labels.npz; raises DataFormatError naming the file and the key.

    Only `keys` are decompressed (a loader that needs one mask skips the other); fields not read
    are None.
    """
    path = Path(path)
    if "semantics" not in keys or not set(keys) <= set(LABEL_KEYS):
        raise ValueError(f"keys must include 'semantics' and be drawn from {LABEL_KEYS}, got {keys}")
    problem = not_a_regular_file(path)  # before np.load: a FIFO would block it
    if problem is not None:
        raise DataFormatError(f"{path}: Occ3D label file {problem}")
    arrays: dict[str, np.ndarray] = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            for key in keys:
                if key not in npz.files:
                    raise DataFormatError(f"{path}: Occ3D label has no key {key!r} (has {sorted(npz.files)})")
                arrays[key] = npz[key]
    except DataFormatError:
        raise
    # A truncated or corrupt npz surfaces as any of these from zipfile / zlib / numpy's header parser.
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: Occ3D label is not a readable npz ({type(exc).__name__}: {exc})") from exc
    for key, array in arrays.items():
        if array.shape != OCC_GRID_SHAPE:
            raise DataFormatError(f"{path}: {key!r} has shape {array.shape}, expected {OCC_GRID_SHAPE}")
        if array.dtype != np.uint8:
            raise DataFormatError(f"{path}: {key!r} has dtype {array.dtype}, expected uint8")
    semantics = arrays["semantics"]
    if int(semantics.max()) >= NUM_OCC_CLASSES:
        raise DataFormatError(
            f"{path}: 'semantics' holds class id {int(semantics.max())}, expected ids in [0, {NUM_OCC_CLASSES})"
        )
    masks = {}
    for key in ("mask_lidar", "mask_camera"):
        if key in arrays:
            if int(arrays[key].max()) > 1:
                raise DataFormatError(f"{path}: {key!r} holds value {int(arrays[key].max())}, expected 0/1")
            masks[key] = arrays[key].view(bool)  # 0/1 uint8 checked above: a free reinterpretation
    return Occ3DLabel(
        semantics_XYZ=semantics,
        mask_lidar_XYZ=masks.get("mask_lidar"),
        mask_camera_XYZ=masks.get("mask_camera"),
    )


def load_scene_split(occ3d_root: Path, split: str) -> list[str]:
    """Scene names of `split` ("train" / "val") from the Occ3D ``annotations.json``."""
    if split not in SPLIT_KEYS:
        raise ValueError(f"split must be one of {sorted(SPLIT_KEYS)}, got {split!r}")
    path = Path(occ3d_root) / ANNOTATIONS_FILENAME
    if not path.is_file():
        raise DataFormatError(f"{path}: Occ3D annotations file is missing")
    try:
        content = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: not valid JSON ({exc})") from exc
    key = SPLIT_KEYS[split]
    scenes = content.get(key) if isinstance(content, dict) else None
    if not isinstance(scenes, list) or not all(isinstance(s, str) for s in scenes):
        raise DataFormatError(f"{path}: field {key!r} must be a list of scene names")
    # Each name becomes gts/<scene>/ (and a prepared record's occ_path): refused unless a safe name.
    return [check_name(scene, f"{path}: field {key!r}[{i}]") for i, scene in enumerate(scenes)]
