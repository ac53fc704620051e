"""Temporaries a killed writer left (`.<name>.partial-<pid>`, `.<name>.old-<pid>`, `.<name>.tmp-<pid>`,
a checkpoint's `.tmp-step_N`) are deleted by the next writer of the same folder when their PID is dead,
and kept when it is alive; a dead writer's `.old-` folder survives while it is the only copy."""

from __future__ import annotations

import pytest

from occvla.cli import main
from occvla.output_dir import remove_stale_temps, remove_stale_temps_within

from .outputs_faults import dead_pid, sleeper


@pytest.fixture
def pids():
    live = sleeper()
    yield {"dead": dead_pid(), "live": live.pid}
    live.kill()
    live.wait()


def _leftover(path):
    path.mkdir(parents=True)
    (path / "part.json").write_text("{}")
    return path


def test_prepare_deletes_dead_writers_temporaries_and_keeps_live_ones(fault_world, tmp_path, pids):
    out = tmp_path / "prep"
    dead_partial = _leftover(tmp_path / f".prep.partial-{pids['dead']}")
    dead_old = _leftover(tmp_path / f".prep.old-{pids['dead']}")
    live_partial = _leftover(tmp_path / f".prep.partial-{pids['live']}")
    other_folders = _leftover(tmp_path / f".other.partial-{pids['dead']}")  # another folder's: not prepare's to clean
    args = ["prepare", "--synthetic", str(fault_world["world"]), "--split", "train", "--out", str(out)]
    assert main(args) == 0
    assert not dead_partial.exists() and live_partial.exists() and other_folders.exists()
    assert dead_old.exists()  # the run found no prep/: the .old- folder was then the only copy of it
    assert main([*args, "--overwrite"]) == 0
    assert not dead_old.exists() and live_partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([".other.partial-" + str(pids["dead"]), "prep",
                                                                 f".prep.partial-{pids['live']}"])


def test_synth_deletes_a_dead_writers_partial_world(tmp_path, pids):
    dead = _leftover(tmp_path / f".w.partial-{pids['dead']}")
    live = _leftover(tmp_path / f".w.partial-{pids['live']}")
    assert main(["synth", "--out", str(tmp_path / "w"), "--scenes", "2", "--frames-per-scene", "2", "--workers", "1",
                 "--no-progress"]) == 0
    assert not dead.exists() and live.exists() and (tmp_path / "w" / "synth_meta.json").is_file()


def test_a_run_directory_loses_dead_writers_temporaries_only(tmp_path, pids):
    run = tmp_path / "run"
    dead = _leftover(run / f".tokenizer.tmp-{pids['dead']}")
    live = _leftover(run / f".tokenizer.tmp-{pids['live']}")
    kept = _leftover(run / "tokenizer")
    assert remove_stale_temps_within(run) == [dead]
    assert live.exists() and kept.exists()
    assert remove_stale_temps(run) == []  # nothing beside it


def test_training_start_deletes_a_checkpoint_save_that_was_killed(fault_world, tmp_path, pids):
    from occvla.models.checkpoint import CHECKPOINTS_DIR

    run = tmp_path / "run"
    killed_save = _leftover(run / CHECKPOINTS_DIR / ".tmp-step_00000009")
    dead_tokenizer = _leftover(run / f".tokenizer.tmp-{pids['dead']}")
    args = ["train", "--config", "tiny", "--stage", "vqvae", "--data", str(fault_world["world"] / "occ3d"),
            "--out", str(run), "--no-progress"]
    for item in ["global_batch_size=2", "micro_batch_size=1", "val_batches=0", "optim.warmup_steps=1", "max_steps=1",
                 "checkpoint_every=1"]:
        args += ["--set", item]
    assert main(args) == 0
    assert not killed_save.exists() and not dead_tokenizer.exists()
    assert (run / CHECKPOINTS_DIR / "step_00000001" / "manifest.json").is_file()
