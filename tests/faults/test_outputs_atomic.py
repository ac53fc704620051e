"""occvla.atomic_write: a file or folder written through a temporary beside it is the old one or the new
one, never half; a failure midway leaves the old one as it was and no temporary; the temporaries carry
the names occvla.output_dir's stale-temp cleanup deletes once their writer is dead."""

from __future__ import annotations

import os
import stat

import pytest

from occvla import atomic_write as aw
from occvla.output_dir import remove_stale_temps, remove_stale_temps_within

from .outputs_faults import dead_pid


class Interrupted(Exception):
    pass


def _files(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---- files --------------------------------------------------------------------------------------
def test_text_and_bytes_are_written_as_a_plain_write_would(tmp_path):
    text = '{\n "a": "\u00e9t\u00e9"\n}\n'
    (tmp_path / "plain.json").write_text(text)
    assert aw.write_text_atomic(tmp_path / "atomic.json", text) == tmp_path / "atomic.json"
    assert (tmp_path / "atomic.json").read_bytes() == (tmp_path / "plain.json").read_bytes()
    aw.write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01", fsync=True)
    aw.write_text_atomic(tmp_path / "t.txt", "x", fsync=True)
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01" and (tmp_path / "t.txt").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["atomic.json", "b.bin", "plain.json", "t.txt"]


def test_the_file_is_written_under_its_temporary_name_then_renamed(tmp_path):
    path, seen = tmp_path / "metrics.json", []

    def write(tmp):
        seen.append(tmp.name)
        assert not path.exists()  # the target gets its name only when complete
        tmp.write_text("new")

    aw.write_file_atomic(path, write)
    assert seen == [f".metrics.json.partial-{os.getpid()}"] and path.read_text() == "new"
    aw.write_file_atomic(path, lambda tmp: seen.append(tmp.name) or tmp.write_text("x"), tmp=tmp_path / "m.tmp")
    assert seen[-1] == "m.tmp"


@pytest.mark.parametrize("make_tmp", [lambda p: None, lambda p: aw.unique_temp(p, ".partial")])
def test_a_failure_mid_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, make_tmp):
    path = tmp_path / "report.md"
    path.write_text("old")

    def write_half_then_fail(tmp):
        tmp.write_text("ne")
        raise Interrupted

    with pytest.raises(Interrupted):
        aw.write_file_atomic(path, write_half_then_fail, tmp=make_tmp(path))
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"] and path.read_text() == "old"


def test_a_unique_temporary_is_private_and_named_after_its_target(tmp_path):
    tmp = aw.unique_temp(tmp_path / "labels.npz", ".partial")
    assert tmp.parent == tmp_path and tmp.name.startswith(".labels.npz.") and tmp.name.endswith(".partial")
    assert stat.S_IMODE(tmp.stat().st_mode) == 0o600 and tmp.read_bytes() == b""


# ---- folders ------------------------------------------------------------------------------------
def test_a_folder_is_built_beside_its_target_and_replaces_it_whole(tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    (out / "old.json").write_text("old")
    leftover = tmp_path / f".eval.partial-{os.getpid()}"  # this PID's earlier attempt
    leftover.mkdir()
    (leftover / "stale.json").write_text("stale")
    with aw.dir_swapped_in(out) as tmp:
        assert tmp == leftover and tmp.is_dir() and list(tmp.iterdir()) == []
        assert _files(out) == {"old.json": b"old"}  # the previous folder stays whole meanwhile
        (tmp / "new.json").write_text("new")
    assert _files(out) == {"new.json": b"new"}
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]


def test_a_failure_while_building_keeps_the_old_folder_and_leaves_no_temporary(tmp_path):
    out = tmp_path / "split"
    out.mkdir()
    (out / "summary.json").write_text("old")
    with pytest.raises(Interrupted), aw.dir_swapped_in(out) as tmp:
        (tmp / "frames").mkdir()
        (tmp / "frames" / "a.json").write_text("{}")
        raise Interrupted
    assert _files(out) == {"summary.json": b"old"} and [p.name for p in tmp_path.iterdir()] == ["split"]
    with pytest.raises(Interrupted), aw.dir_swapped_in(tmp_path / "new") as tmp:
        raise Interrupted
    assert [p.name for p in tmp_path.iterdir()] == ["split"]


def test_a_folder_the_writer_creates_and_named_temporaries(tmp_path):
    out = tmp_path / "policy"
    tmp, old = tmp_path / ".tmp-policy", tmp_path / ".tmp-replaced-policy"
    for content in ("first", "second"):
        with aw.dir_swapped_in(out, tmp=tmp, old=old, create=False) as building:
            assert building == tmp and not tmp.exists()
            tmp.mkdir()
            (tmp / "weights").write_text(content)
    assert _files(out) == {"weights": b"second"} and [p.name for p in tmp_path.iterdir()] == ["policy"]


def test_swap_renames_the_previous_folder_aside_before_deleting_it(tmp_path, monkeypatch):
    out, tmp, old = tmp_path / "w", tmp_path / ".w.partial-1", tmp_path / ".w.old-1"
    out.mkdir()
    (out / "v").write_text("1")
    tmp.mkdir()
    (tmp / "v").write_text("2")
    removed = []
    monkeypatch.setattr(aw.shutil, "rmtree", lambda path, **kw: removed.append((path, _files(path))))
    aw.swap_dir_in(tmp, out, old)
    assert removed == [(old, {"v": b"1"})] and _files(out) == {"v": b"2"} and not tmp.exists()


# ---- the names the stale-temp cleanup knows ---------------------------------------------------------
def test_a_dead_writers_temporaries_are_what_the_cleanup_deletes(tmp_path, monkeypatch):
    out = tmp_path / "prep"
    out.mkdir()
    mine = [aw.hidden_temp(out, kind) for kind in ("partial", "tmp", "old")]
    pid = dead_pid()
    monkeypatch.setattr(aw.os, "getpid", lambda: pid)
    dead = [aw.hidden_temp(out, kind) for kind in ("partial", "tmp", "old")]
    inner = [aw.hidden_temp(out / "tokenizer", "tmp"), aw.hidden_temp(out / "data.json", "tmp")]
    monkeypatch.undo()
    for path in [*mine, *dead, *inner]:
        path.mkdir()
    assert sorted(remove_stale_temps(out)) == sorted(dead)
    assert all(p.exists() for p in mine)  # this (live) process's own are kept
    assert sorted(remove_stale_temps_within(out)) == sorted(inner)
