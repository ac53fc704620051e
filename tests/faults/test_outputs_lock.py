"""One writer per output folder: a second writer is refused at once naming the holder's PID, the first
finishes intact, and a writer killed with SIGKILL leaves no lock that blocks the next one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from occvla.cli import main
from occvla.models.checkpoint import CHECKPOINTS_DIR, list_checkpoints
from occvla.output_dir import OutputBusyError, lock_path, output_lock
from occvla.train.metrics_log import read_metrics

from .outputs_faults import changes, lock_holder, tree_state, wait_for

# The tiny VQ-VAE stage, as short as a real run gets (tests/train/runs.py); 4 steps, a checkpoint every 2.
STEPS = 4
VQVAE_RUN = ["global_batch_size=2", "micro_batch_size=1", "val_batches=1", "optim.warmup_steps=2",
             f"max_steps={STEPS}", "checkpoint_every=2"]


def _train_cmd(data, out, seed: int) -> list[str]:
    cmd = [sys.executable, "-m", "occvla.cli", "train", "--config", "tiny", "--stage", "vqvae", "--data", str(data),
           "--out", str(out), "--no-progress"]
    for item in [*VQVAE_RUN, f"seed={seed}"]:
        cmd += ["--set", item]
    return cmd


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("RANK", None)
    env.pop("WORLD_SIZE", None)
    return env


def _holder_pid(out) -> int | None:
    try:
        return json.loads(lock_path(out).read_text())["pid"]
    except (FileNotFoundError, ValueError, KeyError):
        return None


def test_second_training_into_one_out_is_refused_naming_the_pid_and_the_first_completes(fault_world, tmp_path):
    run = tmp_path / "run"
    first = subprocess.Popen(_train_cmd(fault_world["world"] / "occ3d", run, seed=0), env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: _holder_pid(run) == first.pid, 120, "the first training to take the lock")
        os.kill(first.pid, signal.SIGSTOP)  # it holds the lock, whatever the machine's speed
        try:
            second = subprocess.run(_train_cmd(fault_world["world"] / "occ3d", run, seed=5), env=_env(),
                                    capture_output=True, text=True, timeout=240)
        finally:
            os.kill(first.pid, signal.SIGCONT)
        out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert second.returncode == 1
    assert f"{run}: another writer holds it: PID {first.pid} (occvla train)" in second.stderr
    assert first.returncode == 0, err[-3000:]
    # The first run alone, complete: its seed, its checkpoints, one metrics row per logged step.
    assert json.loads((run / "config.json").read_text())["seed"] == 0
    assert [step for step, _ in list_checkpoints(run / CHECKPOINTS_DIR)] == [2, 4]
    assert [r["step"] for r in read_metrics(run, "train")] == list(range(1, STEPS + 1))
    assert not lock_path(run).exists()  # released on exit


@pytest.mark.parametrize("command", ["prepare", "synth"])
def test_second_writer_is_refused_at_once_naming_the_holder_and_nothing_changes(command, fault_world, tmp_path,
                                                                                capsys):
    out = tmp_path / "out"
    args = {"prepare": ["prepare", "--synthetic", str(fault_world["world"]), "--split", "train", "--out", str(out)],
            "synth": ["synth", "--out", str(out), "--scenes", "2", "--frames-per-scene", "2", "--workers", "1",
                      "--no-progress"]}[command]
    holder = lock_holder(out, command)
    try:
        before = tree_state(tmp_path)
        assert main(args) == 2
        assert f"{out}: another writer holds it: PID {holder.pid} (occvla {command})" in capsys.readouterr().err
        assert changes(before, tree_state(tmp_path)) == {}
    finally:
        holder.kill()
        holder.wait()


def test_eval_refused_while_another_eval_writes_the_same_out(fault_world, fault_run, tmp_path, capsys):
    out = tmp_path / "eval"
    holder = lock_holder(out, "eval")
    try:
        assert main(["eval", "--split", str(fault_world["val"]), "--checkpoint", str(fault_run), "--out", str(out),
                     "--no-progress"]) == 2
        assert f"another writer holds it: PID {holder.pid} (occvla eval)" in capsys.readouterr().err
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()


def test_a_sigkilled_writer_leaves_no_lock_that_blocks_the_next(fault_world, tmp_path, capsys):
    out = tmp_path / "prep"
    holder = lock_holder(out, "prepare")
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    assert lock_path(out).exists()  # the file stays, the flock died with its process
    assert main(["prepare", "--synthetic", str(fault_world["world"]), "--split", "train", "--out", str(out)]) == 0
    assert (out / "summary.json").is_file() and not lock_path(out).exists()


def test_lock_is_released_when_the_writer_fails(tmp_path):
    with pytest.raises(RuntimeError), output_lock(tmp_path / "out", "prepare"):
        raise RuntimeError("the write failed")
    with output_lock(tmp_path / "out", "prepare"):
        with pytest.raises(OutputBusyError, match=f"PID {os.getpid()} .occvla prepare."):
            with output_lock(tmp_path / "out", "prepare"):
                pass
    assert list(tmp_path.iterdir()) == []

