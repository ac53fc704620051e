import json
from pathlib import Path

import pytest
from PIL import Image

from occvla.cli import main as occvla_main


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> Path:
    """A micro synthetic world, prepared (train split)."""
    from occvla.data.prepare import PrepareSources, prepare_split

    root = tmp_path_factory.mktemp("viz")
    assert occvla_main(["synth", "--out", str(root / "world"), "--scenes", "1", "--frames-per-scene", "11",
                        "--image-size", "112", "--val-fraction", "0", "--seed", "1", "--workers", "1",
                        "--no-progress"]) == 0
    prepare_split(PrepareSources.synthetic(root / "world"), "train", root / "prep")
    return root / "prep"


def test_viz_writes_the_tiled_views_and_the_bev_for_an_index_or_a_token(prepared, tmp_path, capsys):
    index = json.loads((prepared / "index.json").read_text())
    token = index["entries"][0]["sample_token"]
    assert occvla_main(["viz", "--split", str(prepared), "--frame", "0", "--out", str(tmp_path)]) == 0
    views, bev = tmp_path / f"{token}_views.png", tmp_path / f"{token}_bev.png"
    assert Image.open(views).size == (3 * 112, 2 * 112)
    assert Image.open(bev).size[0] > 400
    assert occvla_main(["viz", "--split", str(prepared), "--frame", token, "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "b" / f"{token}_bev.png").read_bytes() == bev.read_bytes()
    capsys.readouterr()
    assert occvla_main(["viz", "--split", str(prepared), "--frame", "999", "--out", str(tmp_path)]) == 2
    assert "neither a sample token" in capsys.readouterr().err
