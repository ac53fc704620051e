"""An input path that is no regular file (a link to /dev/zero, a FIFO, a folder) is refused saying what
it is, not as "missing", and before it is opened: a FIFO would block the reader until something wrote
to it. And `--frame` takes a sample token or an index in the range its message gives: "-1" was
Python's last frame while the message said [0, N)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
from pathlib import Path

import pytest
from PIL import Image

from occvla.cli import main
from occvla.data.errors import DataFormatError
from occvla.data.processor import load_image
from occvla.data.records import read_record

from .boundaries_world import copy_tree, copy_world, key_data, micro_prepared, tiny_run, train_chain

BLOCKED_AFTER_S = 20


@contextlib.contextmanager
def _not_blocking():
    """Fail, instead of hanging the suite, if the body blocks (opening a FIFO waits for a writer)."""
    def blocked(signum, frame):
        raise AssertionError(f"blocked for {BLOCKED_AFTER_S} s: a FIFO was opened")

    previous = signal.signal(signal.SIGALRM, blocked)
    signal.alarm(BLOCKED_AFTER_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _plant(path: Path, kind: str) -> str:
    """Replace the file at `path` by `kind`; -> the words the refusal must use."""
    path.unlink()
    if kind == "device link":
        path.symlink_to("/dev/zero")
        return "is not a regular file but a character device (a link to /dev/zero)"
    if kind == "fifo":
        os.mkfifo(path)
        return "is not a regular file but a FIFO (named pipe)"
    if kind == "folder":
        path.mkdir()
        return "is not a regular file but a folder"
    path.symlink_to(path.parent / "nothing-here.jpg")
    return f"is missing (a link to {path.parent / 'nothing-here.jpg'}, which does not exist)"


KINDS = ["device link", "fifo", "folder", "dangling link"]


@pytest.mark.parametrize("kind", KINDS)
def test_prepare_says_what_a_camera_image_is_when_it_is_no_regular_file(kind, tmp_path, capsys):
    world = copy_world(tmp_path)
    _, chain = train_chain(world)
    path = world / "nuscenes" / key_data(world, chain[2], "CAM_FRONT")["filename"]
    words = _plant(path, kind)
    with _not_blocking():
        assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(tmp_path / "p")]) == 2
    assert f"{chain[2]}: camera image {path} (CAM_FRONT) {words}" in capsys.readouterr().err


def test_prepare_says_what_an_occ3d_label_is_when_it_is_no_regular_file(tmp_path, capsys):
    world = copy_world(tmp_path)
    scene, chain = train_chain(world)
    path = world / "occ3d" / "gts" / scene / chain[1] / "labels.npz"
    words = _plant(path, "fifo")
    with _not_blocking():
        assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(tmp_path / "p")]) == 2
    assert f"{path}: Occ3D label file {words}" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["device link", "fifo"])
def test_reading_an_image_says_what_it_is_without_opening_it(kind, tmp_path):
    path = tmp_path / "front.jpg"
    Image.new("RGB", (112, 112)).save(path)
    words = _plant(path, kind)
    with _not_blocking(), pytest.raises(DataFormatError, match="^" + re.escape(f"frame x: camera image {path} {words}")):
        load_image(path, 112, "frame x")


def test_predict_images_names_a_fifo_among_the_views(tmp_path, capsys):
    views = [tmp_path / f"view{i}.png" for i in range(6)]
    for view in views:
        Image.new("RGB", (112, 112)).save(view)
    words = _plant(views[1], "fifo")
    ego = tmp_path / "ego.json"
    ego.write_text(json.dumps({"ego_history": [[-4.0, 0], [-3.0, 0], [-2.0, 0], [-1.0, 0]], "velocity": [2.0, 0],
                               "acceleration": [0, 0]}))
    with _not_blocking():
        assert main(["predict", "--checkpoint", str(tiny_run()), "--images", *map(str, views),
                     "--ego-state", str(ego)]) == 2
    assert f"--images CAM_FRONT_LEFT: camera image {views[1]} {words}" in capsys.readouterr().err


def test_a_prepared_record_that_is_a_fifo_is_named_as_one(tmp_path):
    split = copy_tree(micro_prepared() / "train", tmp_path / "train")
    token = json.loads((split / "index.json").read_text())["entries"][0]["sample_token"]
    path = split / "frames" / f"{token}.json"
    words = _plant(path, "fifo")
    with _not_blocking(), pytest.raises(DataFormatError, match="^" + re.escape(f"{path}: file {words}")):
        read_record(split, token)


@pytest.mark.parametrize("frame", ["-1", "-8", "8"])
@pytest.mark.parametrize("command", ["predict", "viz"])
def test_frame_outside_the_range_the_message_gives_is_refused(command, frame, tmp_path, capsys):
    split = micro_prepared() / "train"
    entries = json.loads((split / "index.json").read_text())["entries"]
    assert len(entries) == 8
    args = {"predict": ["predict", "--checkpoint", str(tiny_run()), "--split", str(split)],
            "viz": ["viz", "--split", str(split), "--out", str(tmp_path / "viz")]}[command]
    assert main([*args, "--frame", frame]) == 2
    assert f"--frame {frame!r} is neither a sample token of the split nor an index in [0, 8)" in capsys.readouterr().err
    assert not (tmp_path / "viz").exists()
