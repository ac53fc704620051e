"""Same seed + args -> byte-identical output, whatever the worker count; another seed differs."""

import hashlib
from pathlib import Path


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_is_byte_identical_and_independent_of_workers(world, make_world, tmp_path):
    again = make_world(tmp_path / "again", workers=2)
    a, b = tree_digest(world), tree_digest(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert any(k.endswith(".jpg") for k in a) and any(k.endswith("labels.npz") for k in a)


def test_another_seed_gives_another_world(world, make_world, tmp_path):
    other = make_world(tmp_path / "other", seed=8, scenes=1, frames_per_scene=2)
    a, b = tree_digest(world), tree_digest(other)
    table = "nuscenes/v1.0-synth/sample.json"
    assert a[table] != b[table]
