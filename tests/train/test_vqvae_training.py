"""The training loop on the VQ-VAE stage: one process vs DDP, SIGKILL + resume, failures (FSDP2 is
tested on the tiny OccVLA, test_occvla_stages.py).

Data: a small Occ3D root built from the real Occ3D-nuScenes sample label (see conftest.py for the
source and licence). Every compared run uses one CPU thread per process (see runs.py).
"""

import functools
import hashlib
import json
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from occvla.models.checkpoint import CHECKPOINTS_DIR, list_checkpoints
from occvla.models.config_io import config_to_json
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.train import loop
from occvla.train.loop import DataError, NonFiniteLossError, train
from occvla.train.metrics_log import read_metrics
from occvla.train.stages import build_task, resolve_config
from occvla.train.vqvae_task import build_vqvae_task

from .conftest import write_occ3d_root
from .runs import (
    VQVAE_QUICK,
    cli_args,
    final_weights,
    gradient_recorder,
    max_abs_diff,
    one_thread,
    read_json,
    recorded_gradients,
    run_cli,
    run_instrumented,
    subprocess_env,
    train_losses,
)

STEPS = 4
COMMON = [*VQVAE_QUICK, f"max_steps={STEPS}"]


@pytest.fixture(scope="module")
def reference_run(occ3d_root, tmp_path_factory):
    """One process, 2 micro-batches accumulated per step, checkpoints at steps 2 and 4."""
    out = tmp_path_factory.mktemp("reference")
    config = resolve_config("tiny", Stage.VQVAE, [*COMMON, "checkpoint_every=2"])
    with one_thread():
        result = train(config, functools.partial(build_task, data=occ3d_root), out, progress=False)
    return out, result


def test_the_vqvae_loss_falls_and_the_run_is_observable(reference_run):
    out, result = reference_run
    losses = train_losses(out)
    assert sorted(losses) == list(range(1, STEPS + 1))
    assert losses[STEPS] < 0.9 * losses[1], losses
    assert {"loss", "ce", "lovasz", "vq", "occ_miou_pct", "occ_geometric_iou_pct"} <= set(result.validation)
    assert read_json(out / "config.json")["stage"] == "vqvae"
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert [s for s, _ in list_checkpoints(out / CHECKPOINTS_DIR)] == [2, 4]


def test_two_process_ddp_gives_the_single_process_losses_and_weights(reference_run, occ3d_root, tmp_path):
    ref_out, _ = reference_run
    run_cli(cli_args("tiny", "vqvae", occ3d_root, tmp_path, [*COMMON, f"checkpoint_every={STEPS}"]), nproc=2)
    ref, ddp = train_losses(ref_out), train_losses(tmp_path)
    assert ref.keys() == ddp.keys()
    assert max(abs(ref[s] - ddp[s]) for s in ref) <= 1e-6
    assert max_abs_diff(final_weights(ref_out), final_weights(tmp_path)) <= 1e-6


def test_ddp_with_gradient_accumulation_matches_one_process_up_to_fp32_summation_order(occ3d_root, tmp_path, monkeypatch):
    """Global batch 4 of single samples: 4 accumulated on one process, 2 per DDP process (the
    `no_sync` micro-batch is exercised). Summing (g1+g2+g3+g4)/4 in a row and ((g1+g2)/2+(g3+g4)/2)/2
    across processes round differently in fp32, and Adam turns that into weight differences of a few
    1e-6 at lr 1e-3 (measured 3.2e-6 over 4 steps); without accumulation the two are bit-identical
    (the test above).

    Losses and weights alone cannot see the gradient's scale: the raw norms (~100-700) are far above
    the clip of 1.0, and AdamW ignores a uniform scale. So the gradients themselves, as the step sees
    them before clipping, and the logged grad_norm are compared too: both are the mean over the global
    batch, whatever the process count."""
    overrides = [*VQVAE_QUICK, "global_batch_size=4", "max_steps=2", "checkpoint_every=2", "val_batches=0"]
    config = resolve_config("tiny", Stage.VQVAE, overrides)
    monkeypatch.setattr(loop, "_grad_norm", gradient_recorder(loop._grad_norm, tmp_path / "one_grads"))
    with one_thread():
        train(config, functools.partial(build_task, data=occ3d_root), tmp_path / "one", progress=False)
    ddp_run = run_instrumented(cli_args("tiny", "vqvae", occ3d_root, tmp_path / "ddp", overrides),
                               ["--grads", str(tmp_path / "ddp_grads")], nproc=2)
    assert ddp_run.returncode == 0, ddp_run.stderr[-3000:]
    ref, ddp = train_losses(tmp_path / "one"), train_losses(tmp_path / "ddp")
    assert ref.keys() == ddp.keys() == {1, 2}
    assert max(abs(ref[s] - ddp[s]) / abs(ref[s]) for s in ref) <= 1e-6
    assert max_abs_diff(final_weights(tmp_path / "one"), final_weights(tmp_path / "ddp")) <= 1e-5
    norms = {name: {r["step"]: r["grad_norm"] for r in read_metrics(tmp_path / name, "train")} for name in ("one", "ddp")}
    assert min(norms["one"].values()) > 10 * config.optim.grad_clip_norm  # the clip binds: see above
    assert max(abs(norms["one"][s] - norms["ddp"][s]) / norms["one"][s] for s in ref) <= 1e-5, norms
    one_grads, ddp_grads = recorded_gradients(tmp_path / "one_grads"), recorded_gradients(tmp_path / "ddp_grads")
    assert one_grads.keys() == ddp_grads.keys() == {1, 2}
    for step, grads in one_grads.items():
        assert grads.keys() == ddp_grads[step].keys()
        for key, g in grads.items():
            scale = float(g.abs().max())
            # measured: up to 1.3e-7 of the tensor's largest entry at step 1, 4.3e-6 at step 2 (the
            # weights already differ by the rounding of step 1)
            assert float((g - ddp_grads[step][key]).abs().max()) <= 1e-4 * scale + 1e-8, (step, key)
        total = torch.cat([g.flatten() for g in grads.values()]).norm()
        assert abs(float(total) - norms["one"][step]) <= 1e-4 * norms["one"][step]


_KILL_WHILE_SAVING_STEP_4 = textwrap.dedent("""
    import functools, os, signal, sys
    from pathlib import Path
    from occvla.models.checkpoint import MANIFEST_FILE
    import occvla.train.checkpoint as ckpt
    from occvla.models.stage import Stage
    from occvla.train.loop import train
    from occvla.train.stages import build_task, resolve_config

    real_write = ckpt._fsync_write_text
    def write_then_die_on_the_step_4_manifest(path, text):
        if path.name == MANIFEST_FILE and '"step": 4' in text:
            os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no flush: as if the node died
        real_write(path, text)
    ckpt._fsync_write_text = write_then_die_on_the_step_4_manifest
    data, out, overrides = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
    config = resolve_config("tiny", Stage.VQVAE, overrides)
    train(config, functools.partial(build_task, data=data), out, progress=False)
""")


def test_sigkill_mid_run_then_resume_reproduces_the_uninterrupted_run_exactly(reference_run, occ3d_root, tmp_path):
    ref_out, _ = reference_run
    overrides = [*COMMON, "checkpoint_every=2"]
    killed = subprocess.run(
        [sys.executable, "-c", _KILL_WHILE_SAVING_STEP_4, str(occ3d_root), str(tmp_path), *overrides],
        env=subprocess_env(), capture_output=True, text=True, timeout=240,
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    ckpts = tmp_path / CHECKPOINTS_DIR
    # Step 4 was trained and logged, its checkpoint half-written; only step 2 is complete.
    assert [s for s, _ in list_checkpoints(ckpts)] == [2]
    assert (ckpts / ".tmp-step_00000004" / "model.safetensors").is_file()
    assert sorted(train_losses(tmp_path)) == [1, 2, 3, 4]
    run_cli([*cli_args("tiny", "vqvae", occ3d_root, tmp_path, overrides), "--resume"])
    ref, resumed = train_losses(ref_out), train_losses(tmp_path)
    assert resumed == ref  # exactly, step by step (steps 3-4 recomputed after the resume)
    assert max_abs_diff(final_weights(ref_out), final_weights(tmp_path)) == 0.0


def test_a_non_finite_loss_stops_the_run_naming_step_and_terms_and_keeps_the_last_checkpoint(occ3d_root, tmp_path):
    def builder(config, info):
        task = build_vqvae_task(config, info, occ3d_root)
        real_loss, calls = task.loss_fn, []

        def loss_that_blows_up_at_step_3(model, batch):
            out = real_loss(model, batch)
            calls.append(1)
            if len(calls) == 3:  # one micro-batch per step here
                out.terms["ce"] = out.terms["ce"] * float("inf")
                out.total = out.total * float("nan")
            return out

        task.loss_fn = loss_that_blows_up_at_step_3
        return task

    config = resolve_config("tiny", Stage.VQVAE, ["global_batch_size=1", "micro_batch_size=1", "max_steps=5",
                                                  "checkpoint_every=2", "val_batches=1"])
    with one_thread(), pytest.raises(
        NonFiniteLossError, match=r"non-finite loss at step 3 \(loss=nan, ce=inf, lovasz=.*step_00000002"
    ):
        train(config, builder, tmp_path, progress=False)
    assert [s for s, _ in list_checkpoints(tmp_path / CHECKPOINTS_DIR)] == [2]


def test_a_frame_that_cannot_be_loaded_is_named(tmp_path):
    root = write_occ3d_root(tmp_path / "occ3d", train_frames=2, val_frames=0)
    bad = root / "gts" / "scene-0000" / "token0001" / "labels.npz"
    bad.write_bytes(bad.read_bytes()[:1000])  # truncated
    config = resolve_config("tiny", Stage.VQVAE, ["global_batch_size=2", "micro_batch_size=2", "max_steps=1"])
    with pytest.raises(DataError, match=r"scene-0000/token0001 .*labels.npz.*not a readable npz"):
        train(config, functools.partial(build_task, data=root), tmp_path / "run", progress=False)
    np.testing.assert_equal(list_checkpoints(tmp_path / "run" / CHECKPOINTS_DIR), [])


def test_init_from_a_vqvae_run_starts_from_its_weights_and_anything_else_is_refused(reference_run, occ3d_root,
                                                                                     tmp_path):
    """A VQ-VAE fine-tune (the base's on a new world): init_from a VQ-VAE run loads its last checkpoint's
    architecture and weights; an OccVLA stage's starting points are refused, never silently ignored."""
    ref_out, _ = reference_run
    config = resolve_config("tiny", Stage.VQVAE, [*COMMON, f"init_from={ref_out}"])
    task = build_vqvae_task(config, None, occ3d_root)
    started = task.model.state_dict()
    trained = final_weights(ref_out)
    assert set(started) == set(trained)
    assert all(torch.equal(started[k], trained[k]) for k in trained)
    fresh = build_vqvae_task(resolve_config("tiny", Stage.VQVAE, COMMON), None, occ3d_root).model.state_dict()
    assert not all(torch.equal(fresh[k], trained[k]) for k in trained)
    for name in ("backbone_dir", "vqvae_from"):
        with pytest.raises(ValueError, match=f"{name} is an OccVLA stage's start"):
            build_vqvae_task(resolve_config("tiny", Stage.VQVAE, [*COMMON, f"{name}={ref_out}"]), None, occ3d_root)
    # An OccVLA run's config.json is not a VQ-VAE's: named, with what init_from must be.
    step_dir = list_checkpoints(ref_out / CHECKPOINTS_DIR)[-1][1]
    occvla_like = shutil.copytree(step_dir, tmp_path / "checkpoints" / step_dir.name)
    config_json = (config_to_json(preset("tiny")) + "\n").encode()
    (occvla_like / "config.json").write_bytes(config_json)
    manifest = json.loads((occvla_like / "manifest.json").read_text())
    manifest["files"]["config.json"] = {"bytes": len(config_json), "sha256": hashlib.sha256(config_json).hexdigest()}
    (occvla_like / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="a vqvae run's init_from must be a scene VQ-VAE run"):
        build_vqvae_task(resolve_config("tiny", Stage.VQVAE, [*COMMON, f"init_from={occvla_like}"]), None, occ3d_root)
