"""The tiny world the boundary faults are planted in, and the tools to plant them.

One micro world per test process (2 scenes x 8 key frames at 112 px, written by the project's own
`occvla synth`; one scene in train, one in val) and its prepared splits; each test works on a copy.
No conftest: the folder's other suites keep their own fixtures.
"""

from __future__ import annotations

import atexit
import functools
import json
import shutil
import struct
import tempfile
import zlib
from pathlib import Path

TABLES = "nuscenes/v1.0-synth"
SCENES, FRAMES, IMAGE_PX = 2, 8, 112


@functools.cache
def _root() -> Path:
    root = Path(tempfile.mkdtemp(prefix="occvla-faults-"))
    atexit.register(shutil.rmtree, root, True)
    return root


@functools.cache
def micro_world() -> Path:
    """Read-only: copy it (`copy_world`) before planting anything."""
    from occvla.cli import main

    world = _root() / "world"
    assert main(["synth", "--out", str(world), "--scenes", str(SCENES), "--frames-per-scene", str(FRAMES),
                 "--image-size", str(IMAGE_PX), "--seed", "0", "--workers", "1", "--no-progress"]) == 0
    return world


@functools.cache
def one_scene_world() -> Path:
    """1 train scene x 5 key frames, no val: every record in its tables is one prepare reads (fuzzing)."""
    from occvla.cli import main

    world = _root() / "one_scene_world"
    assert main(["synth", "--out", str(world), "--scenes", "1", "--frames-per-scene", "5", "--val-fraction", "0",
                 "--image-size", str(IMAGE_PX), "--seed", "0", "--workers", "1", "--no-progress"]) == 0
    return world


@functools.cache
def micro_prepared() -> Path:
    """The micro world prepared: `<dir>/train`, `<dir>/val` (val with train's tokenizer). Read-only."""
    from occvla.cli import main

    prepared = _root() / "prepared"
    world = micro_world()
    assert main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(prepared / "train")]) == 0
    assert main(["prepare", "--synthetic", str(world), "--split", "val", "--out", str(prepared / "val"),
                 "--tokenizer-from", str(prepared / "train" / "tokenizer")]) == 0
    return prepared


@functools.cache
def tiny_run() -> Path:
    """An untrained tiny OccVLA saved as a run (checkpoint + config.json + tokenizer), as
    `occvla eval` / `predict` read it. Read-only."""
    from occvla.data.tokenizer import load_tokenizer
    from occvla.eval.trained_model import save_inference_checkpoint
    from occvla.models.occvla import OccVLA
    from occvla.models.presets import preset

    run = _root() / "tiny_run"
    tokenizer = load_tokenizer(micro_prepared() / "train" / "tokenizer")
    save_inference_checkpoint(OccVLA(preset("tiny").with_tokenizer(tokenizer)), run, "tiny")
    tokenizer.save_pretrained(str(run / "tokenizer"))
    return run


def copy_world(tmp_path: Path) -> Path:
    return Path(shutil.copytree(micro_world(), tmp_path / "world"))


def copy_tree(source: Path, dest: Path) -> Path:
    return Path(shutil.copytree(source, dest))


def table(world: Path, name: str) -> list[dict]:
    return json.loads((world / TABLES / f"{name}.json").read_text())


def write_table(world: Path, name: str, rows: list[dict]) -> None:
    (world / TABLES / f"{name}.json").write_text(json.dumps(rows))


DELETE = object()  # as a value in edit_record: remove the field


def edit_record(world: Path, name: str, token: str, **changes) -> dict:
    """Set fields of one table record (`changes`; a value of `DELETE` removes the field)."""
    rows = table(world, name)
    row = next(r for r in rows if r["token"] == token)
    for key, value in changes.items():
        if value is DELETE:
            del row[key]
        else:
            row[key] = value
    write_table(world, name, rows)
    return row


def train_chain(world: Path) -> tuple[str, list[str]]:
    """(scene name, sample tokens in order) of the train scene."""
    train = json.loads((world / "occ3d" / "annotations.json").read_text())["train_split"]
    scene = next(s for s in table(world, "scene") if s["name"] == train[0])
    samples = {s["token"]: s for s in table(world, "sample")}
    chain, token = [], scene["first_sample_token"]
    while token:
        chain.append(token)
        token = samples[token]["next"]
    return scene["name"], chain


def key_data(world: Path, sample_token: str, channel: str) -> dict:
    """The key-frame sample_data record of `channel` for a sample."""
    sensors = {s["token"]: s["channel"] for s in table(world, "sensor")}
    channel_of = {c["token"]: sensors[c["sensor_token"]] for c in table(world, "calibrated_sensor")}
    return next(d for d in table(world, "sample_data")
                if d["sample_token"] == sample_token and d["is_key_frame"]
                and channel_of[d["calibrated_sensor_token"]] == channel)


def prepare_train(world: Path, out: Path, *flags: str) -> int:
    from occvla.cli import main

    return main(["prepare", "--synthetic", str(world), "--split", "train", "--out", str(out), *flags])


def strict_then_skip(world: Path, tmp_path: Path, capsys, message: str) -> dict:
    """Strict: exit 2 naming the culprit, no split. --skip-bad: a split whose summary lists the frames
    skipped, each with the same reason. Returns that summary."""
    assert prepare_train(world, tmp_path / "strict") == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not (tmp_path / "strict").exists()
    assert prepare_train(world, tmp_path / "lenient", "--skip-bad") == 0
    summary = json.loads((tmp_path / "lenient" / "summary.json").read_text())
    assert summary["skipped"] and all(message in s["reason"] for s in summary["skipped"]), summary["skipped"]
    written = {e["sample_token"] for e in json.loads((tmp_path / "lenient" / "index.json").read_text())["entries"]}
    assert written.isdisjoint(s["key"] for s in summary["skipped"])
    assert len(written) + summary["num_skipped"] == summary["num_key_frames"]
    return summary


def png_claiming(path: Path, width: int, height: int) -> Path:
    """A few-hundred-byte PNG whose header claims `width` x `height` pixels (a decompression bomb's
    header: decoding it would allocate width x height x 3 bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    rows = zlib.compress(b"\x00" * 1024)  # far fewer rows than claimed: never decoded anyway
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path
