"""Images: the size is read from the header and checked before any pixel is decoded, wherever occvla
reads one, and the nuScenes devkit's process-wide lift of Pillow's bomb limit is undone."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image, ImageFile

from occvla.cli import main
from occvla.data.errors import DataFormatError
from occvla.data.images import MAX_IMAGE_PIXELS
from occvla.data.processor import load_image

from .boundaries_world import (
    copy_tree,
    copy_world,
    key_data,
    micro_prepared,
    micro_world,
    png_claiming,
    tiny_run,
    train_chain,
)

# Every occvla module imported in a fresh interpreter, then Pillow's limit compared with its default
# (read before anything else is imported). A subprocess: in this one, a test module may have imported
# the devkit directly.
_IMPORT_EVERYTHING = """
import importlib, pkgutil, sys
from PIL import Image
default = Image.MAX_IMAGE_PIXELS
import occvla
names = [m.name for m in pkgutil.walk_packages(occvla.__path__, "occvla.")]
for name in names:
    importlib.import_module(name)
assert "nuscenes.utils.map_mask" in sys.modules, "no occvla module imported the devkit: the test proves nothing"
print(default, Image.MAX_IMAGE_PIXELS, len(names))
"""


def test_importing_every_occvla_module_leaves_pillows_decompression_bomb_limit_at_its_default():
    out = subprocess.run([sys.executable, "-c", _IMPORT_EVERYTHING], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    default, after, modules = (int(v) for v in out.stdout.split())
    assert modules > 50
    assert after == default, f"an import set PIL.Image.MAX_IMAGE_PIXELS to {after} (Pillow's default {default})"


@pytest.fixture()
def no_decoding(monkeypatch):
    """Any decode fails the test: the refusals below must come from the header alone."""
    def refuse(*args, **kwargs):
        raise AssertionError("an image was decoded")

    monkeypatch.setattr(Image.Image, "load", refuse)
    monkeypatch.setattr(ImageFile.ImageFile, "load", refuse)


@pytest.mark.parametrize(("width", "height", "message"), [
    (20000, 20000, r"claims more than 24000000 pixels"),  # beyond twice Pillow's own limit
    (6000, 5000, r"is 6000x5000 = 30000000 pixels, more than the 24000000"),  # beyond occvla's only
])
def test_a_bomb_header_is_refused_before_decoding(tmp_path, no_decoding, width, height, message):
    bomb = png_claiming(tmp_path / "bomb.png", width, height)
    assert bomb.stat().st_size < 1000 and width * height > MAX_IMAGE_PIXELS
    with pytest.raises(DataFormatError, match=rf"^frame x: camera image {bomb} {message}"):
        load_image(bomb, 112, "frame x")


def test_predict_images_refuses_a_bomb_naming_the_file(tmp_path, capsys):
    views = [tmp_path / f"view{i}.png" for i in range(6)]
    for view in views:
        Image.new("RGB", (112, 112)).save(view)
    views[2] = png_claiming(tmp_path / "bomb.png", 20000, 20000)
    ego = tmp_path / "ego.json"
    ego.write_text(json.dumps({"ego_history": [[-4.0, 0], [-3.0, 0], [-2.0, 0], [-1.0, 0]], "velocity": [2.0, 0],
                               "acceleration": [0, 0]}))
    code = main(["predict", "--checkpoint", str(tiny_run()), "--images", *map(str, views), "--ego-state", str(ego),
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert f"--images CAM_FRONT_RIGHT: camera image {views[2]} claims more than" in err and "not decoded" in err
    assert not (tmp_path / "out").exists()


def test_prepare_refuses_a_bomb_by_its_header(tmp_path):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    path = world / "nuscenes" / key_data(world, chain[3], "CAM_BACK")["filename"]
    # The file keeps its .jpg name (Pillow reads the header, not the name); had it been decoded, its few
    # hundred bytes would have failed as truncated, not as too large.
    png_claiming(path, 20000, 20000)
    code = main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(tmp_path / "prep"),
                 "--skip-bad"])
    assert code == 0
    summary = json.loads((tmp_path / "prep" / "summary.json").read_text())
    [skipped] = summary["skipped"]
    assert skipped["key"] == chain[3] and f"camera image {path} (CAM_BACK) claims more than" in skipped["reason"]


def test_prepare_refuses_an_image_of_another_size_than_sample_data_says(tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    path = world / "nuscenes" / key_data(world, chain[2], "CAM_FRONT")["filename"]
    Image.new("RGB", (224, 112)).save(path, format="JPEG")
    assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(tmp_path / "prep")]) == 2
    assert f"{chain[2]}: camera image {path} (CAM_FRONT) is 224x112, sample_data says 112x112" in capsys.readouterr().err
    assert not (tmp_path / "prep").exists()


def test_training_data_refuses_an_image_that_changed_size_since_prepare(tmp_path):
    from occvla.data.dataset import DatasetConfig, DrivingDataset
    from occvla.data.tokenizer import load_tokenizer

    world = copy_tree(micro_world(), tmp_path / "world")
    dataset = DrivingDataset(micro_prepared() / "train", DatasetConfig.tiny(), load_tokenizer(
        micro_prepared() / "train" / "tokenizer"), nuscenes_dataroot=world / "nuscenes")
    camera = dataset.record(0).cameras[4]
    Image.fromarray(np.zeros((200, 300, 3), np.uint8)).save(world / "nuscenes" / camera.path, format="JPEG")
    with pytest.raises(DataFormatError, match=rf"camera image .*{camera.path} is 300x200, the record says 112x112"):
        dataset[0]
