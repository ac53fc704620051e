"""Suite-wide settings. Tests run as 2 xdist workers on a 2-core machine: one intra-op thread per
worker avoids oversubscription (measured ~4x slower with torch's default threads under load).

Hypothesis runs derandomised by default (profile "ci": the examples follow from each test's source,
so CI and every rerun draw the same ones; a failure prints its `@reproduce_failure` blob). The
"explore" profile draws fresh examples each run: `pytest --hypothesis-profile explore`.

The Makefile runs `--dist loadgroup`: the tests of a module that uses a module-scoped fixture are put in
one xdist group, so that fixture (a staged training, an ablation, a demo run) is built once, not once
per worker that happens to receive one of its tests (measured: the stage tests' fixture, 45 s, ran on
both workers)."""

import pytest
import torch
from hypothesis import settings

torch.set_num_threads(1)

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile("ci")


def pytest_collection_modifyitems(items):
    for item in items:
        fixtures = getattr(item, "_fixtureinfo", None)
        if fixtures is None:
            continue
        if any(d.scope == "module" for defs in fixtures.name2fixturedefs.values() for d in defs):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


@pytest.fixture(scope="session")
def write_micro_prepared(tmp_path_factory):
    """Returns `build(scenes, frames) -> (world, prepared)`: a micro world written by the project's own
    `occvla synth` (seed 0, 112 px, one worker) and prepared into prepared/train and prepared/val (val
    tokenized with train's tokenizer). The synthetic world puts one scene of two in train, one in val."""
    from occvla.cli import main

    def build(scenes: int, frames: int, image_px: int = 112):
        root = tmp_path_factory.mktemp("micro")
        world, prepared = root / "world", root / "prepared"
        assert main(["synth", "--out", str(world), "--scenes", str(scenes), "--frames", str(frames),
                     "--image-size", str(image_px), "--seed", "0", "--workers", "1"]) == 0
        assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(prepared / "train")]) == 0
        assert main(["prepare", "--synthetic", str(world), "--split", "val", "--out", str(prepared / "val"),
                     "--tokenizer-from", str(prepared / "train" / "tokenizer")]) == 0
        return world, prepared

    return build
