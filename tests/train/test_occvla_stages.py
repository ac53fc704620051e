"""Stages 1-3 of the tiny OccVLA on a prepared synthetic micro world (made by `occvla synth` and
`occvla prepare` in the fixture): losses fall, the stage-2 decoder stays put while the projector and
queries learn through it, stage 3 plans from cached predicted meta actions, FSDP2 matches one process.

Every stage overfits one fixed global batch (the whole CoT split: global batch = number of frames),
so "the loss falls" is a property of the optimisation, not of which frames a step drew.
"""

import functools
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from occvla.data.dataset import DrivingDataset
from occvla.models.checkpoint import MODEL_FILE, load_model_weights, load_state_strict
from occvla.models.stage import Stage
from occvla.train import plan_cache
from occvla.train.loop import train
from occvla.train.metrics_log import read_metrics
from occvla.train.occvla_task import build_model, build_occvla_task
from occvla.train.splits import locate_splits
from occvla.train.stages import build_task, resolve_config

from .runs import (
    FORK_LAUNCHER,
    cli_args,
    final_weights,
    max_abs_diff,
    one_thread,
    run_cli,
    subprocess_env,
    train_losses,
)

# Frames in the micro train split (3) -> global batch 3, one sample per forward.
OVERFIT = ["global_batch_size=3", "micro_batch_size=1", "optim.warmup_steps=1", "val_batches=1",
           "text_tasks=[cot]", "checkpoint_every=100"]


# Stage 3 steps are the head's MLP on cached VLM outputs (a few ms each), so it runs many.
STEPS = {"1": 4, "2": 6, "3": 100}
# Each term of a stage's loss, last step over first, must fall by at least about half of what this
# seed measures (stage 1 text 6.34 -> 4.73; stage 2 text 4.67 -> 3.93, occ 3.07 -> 2.85). The occupancy
# bound is what makes stage 2's meaningful: with lambda = 0 (the term computed, logged and not trained)
# its total still falls by 15 % through the text, while occ ends at 3.07, where it started.
MAX_LAST_OVER_FIRST = {"1": {"text": 0.87}, "2": {"text": 0.92, "occ": 0.96}}
# Stage 3's logged losses carry the visual dropout's noise (a new mask every step), so its fall is
# measured on the batch without dropout (eval mode), starting head against trained head: L1 2.27 ->
# 1.88 on this seed. Two of the 3 frames are already the constant-velocity rollout (zero residual,
# where L1's gradient is a sign); the third is a scene's first key frame (velocity 0, no history)
# whose 23 m offset the head must learn from the padding flags.
STAGE3_MAX_TRAINED_OVER_START = 0.91


def _run(stage: str, data, out, overrides: list[str]):
    config = resolve_config("tiny", Stage.parse(stage), [*OVERFIT, *overrides])
    with one_thread():
        return train(config, functools.partial(build_task, data=data), out, progress=False), config


@pytest.fixture(scope="module")
def staged_runs(micro_data, tmp_path_factory):
    """vqvae (1 step, for a decoder checkpoint) -> stage 1 -> stage 2 -> stage 3, each a real run."""
    root = tmp_path_factory.mktemp("stages")
    data = micro_data["prepared"]
    runs = {}
    # The VQ-VAE reads the prepared splits' occupancy labels here (an Occ3D root in test_vqvae_training).
    runs["vqvae"], _ = _run("vqvae", data, root / "vqvae",
                            ["max_steps=1", "global_batch_size=1", "text_tasks=[]", "val_batches=0"])
    runs["1"], _ = _run("1", data, root / "s1", [f"max_steps={STEPS['1']}", "optim.lr=2e-3"])
    runs["2"], _ = _run("2", data, root / "s2", [f"max_steps={STEPS['2']}", "optim.lr=1e-3",
                                                   f"init_from={root / 's1'}", f"vqvae_from={root / 'vqvae'}"])
    runs["3"], _ = _run("3", data, root / "s3", [f"max_steps={STEPS['3']}", "optim.lr=3e-3", f"init_from={root / 's2'}"])
    return root, runs


def test_split_sizes_are_what_the_overfit_batches_assume(micro_data):
    train_dir, val_dir = locate_splits(micro_data["prepared"])
    assert val_dir is not None
    from occvla.data.records import read_index

    entries = read_index(train_dir).entries
    assert len(entries) == 9 and sum(e.has_meta_action for e in entries) == 3  # 3 CoT frames


@pytest.mark.parametrize("stage", ["1", "2", "3"])
def test_each_stage_loss_falls(staged_runs, micro_data, stage):
    root, runs = staged_runs
    losses = runs[stage].train_losses
    steps = STEPS[stage]
    assert sorted(losses) == list(range(1, steps + 1))
    if stage == "3":
        _check_stage_3_lowers_its_batch_loss(root, micro_data["prepared"])
    else:
        # Same batch every step. Stage 2 restarts Adam on the stage-1 adapters, so its first update may
        # overshoot the text loss once; the trend must still end at the lowest loss, clearly below the start.
        assert losses[steps] == min(losses.values()), losses
        records = {r["step"]: r for r in read_metrics(root / f"s{stage}", "train")}
        for term, bound in MAX_LAST_OVER_FIRST[stage].items():
            first, last = records[1][term], records[steps][term]
            assert last <= bound * first, (term, first, last)
    assert "meta_velocity_acc_pct" in runs[stage].validation  # predict() ran in the validation pass
    # The run holds what inference needs: the tokenizer and the resolved config beside the checkpoints.
    assert (root / f"s{stage}" / "tokenizer" / "tokenizer.json").is_file()
    assert json.loads((root / f"s{stage}" / "config.json").read_text())["stage"] == stage


def _check_stage_3_lowers_its_batch_loss(root: Path, data: Path) -> None:
    """The planning loss on stage 3's one batch (its cached predicted meta actions, no dropout) with the
    head stage 2 left against the head stage 3 trained."""
    config = resolve_config("tiny", Stage.PLANNING_HEAD, [*OVERFIT, f"init_from={root / 's2'}"])
    task = build_occvla_task(config, None, data)
    model = task.model.eval()
    with torch.no_grad(), one_thread():
        task.prepare(model, torch.device("cpu"), root / "s3")  # reuses s3's plan cache (same source weights)
        batch = task.transform_batch(task.collate([task.train_dataset[i] for i in range(len(task.train_dataset))]))
        start = task.loss_fn(model, batch).terms["plan"].item()
        load_state_strict(model, load_model_weights(root / "s3"), source="s3")
        trained = task.loss_fn(model, batch).terms["plan"].item()
    assert trained <= STAGE3_MAX_TRAINED_OVER_START * start, (start, trained)


def test_stage_2_keeps_the_vqvae_decoder_and_trains_the_projector_and_queries_through_it(staged_runs):
    root, _ = staged_runs
    vqvae, before, after = (load_model_weights(root / name) for name in ("vqvae", "s1", "s2"))
    decoder = [k for k in after if k.startswith("occ_head.decoder.")]
    assert decoder and all(torch.equal(after[k], vqvae[k.removeprefix("occ_head.")]) for k in decoder)
    # The projector and the queries sit *before* the decoder and get no text gradient: they can only
    # have moved through gradient that flowed back through the (frozen-in-place) decoder.
    for prefix in ("occ_head.projector.", "stream.queries_QD", "adapters."):
        keys = [k for k in after if k.startswith(prefix)]
        assert keys and any(not torch.equal(after[k], before[k]) for k in keys), prefix
    # The tiny preset is random-initialised, so stages 1-2 also train the Gemma2 base
    # (OccVLAConfig.train_text_base); stage 3 trains the planning head alone and leaves it as stage 2 left it.
    base = [k for k in after if k.startswith("backbone.model.language_model.layers.")]
    assert base and any(not torch.equal(after[k], before[k]) for k in base)
    planned = load_model_weights(root / "s3")
    assert all(torch.equal(planned[k], after[k]) for k in base)
    # The validation pass decoded occupancy and scored it with the Occ3D metric.
    assert "occ_miou_pct" in staged_runs[1]["2"].validation


def test_stage_3_trains_on_the_cached_predicted_meta_actions(staged_runs, micro_data, tmp_path):
    root, runs = staged_runs
    cache = json.loads((root / "s3" / plan_cache.PLAN_CACHE_FILE).read_text())
    # 1) The cache holds what the stage-2 model predicts for every training frame.
    config = resolve_config("tiny", Stage.PLANNING_HEAD, [*OVERFIT, f"init_from={root / 's2'}"])
    task = build_occvla_task(config, None, micro_data["prepared"])
    dataset: DrivingDataset = task.train_dataset
    batch = task.collate([dataset[i] for i in range(len(dataset))])
    with torch.no_grad(), one_thread():
        predicted = task.model.eval().predict(batch.observation)
    for token, action in zip(batch.sample_tokens, predicted.meta_actions, strict=True):
        assert cache["entries"][token][:2] == [int(action.velocity), int(action.direction)]
    # 2) What the loss sees is the cache, not the labels: give the run a cache (same source weights)
    #    whose actions differ from every label, and record the batches the loss receives.
    labels = {t: (int(v), int(d)) for t, v, d in zip(batch.sample_tokens, batch.targets.meta_velocity_B, batch.targets.meta_direction_B, strict=True)}
    edited = {t: [(v + 1) % 3, (d + 2) % 6, True] for t, (v, d) in labels.items()}
    out = tmp_path / "s3"
    out.mkdir()
    (out / plan_cache.PLAN_CACHE_FILE).write_text(json.dumps({**cache, "entries": edited}))
    seen = {}

    def recording_builder(cfg, info):
        built = build_occvla_task(cfg, info, micro_data["prepared"])
        real = built.loss_fn

        def loss_fn(model, b):
            if model.training:
                for t, v, d in zip(b.sample_tokens, b.targets.meta_velocity_B.tolist(), b.targets.meta_direction_B.tolist(),
                                   strict=True):
                    seen[t] = [v, d]
            return real(model, b)

        built.loss_fn = loss_fn
        return built

    def stage3(steps: int):
        return resolve_config("tiny", Stage.PLANNING_HEAD, [*OVERFIT, f"max_steps={steps}", "val_batches=0",
                                                            "checkpoint_every=1", f"init_from={root / 's2'}"])

    with one_thread():
        train(stage3(1), recording_builder, out, progress=False)
        assert seen == {t: e[:2] for t, e in edited.items()}
        assert all(seen[t] != list(labels[t]) for t in labels)
        # 3) A resumed run reuses the cache made from the same weights instead of predicting again.
        seen.clear()
        result = train(stage3(2), recording_builder, out, resume="latest", progress=False)
    assert result.final_step == 2 and sorted(train_losses(out)) == [1, 2]
    assert seen == {t: e[:2] for t, e in edited.items()}


def test_stage_3_with_ground_truth_meta_actions_plans_from_the_labels(micro_data, tmp_path):
    config = resolve_config("tiny", Stage.PLANNING_HEAD, [*OVERFIT, "meta_action_source=ground_truth"])
    task = build_occvla_task(config, None, micro_data["prepared"])
    # No batch rewriting and no meta-action cache; the model plans from the batch, never generating in
    # a step (prepare caches the VLM's pooled visual vectors only).
    assert task.transform_batch is None
    assert task.model.config.planning_meta_source.value == "ground_truth"
    with one_thread():
        task.prepare(task.model, torch.device("cpu"), tmp_path)
    assert not (tmp_path / plan_cache.PLAN_CACHE_FILE).exists()


def test_stage_3_loss_on_the_cached_visual_vectors_is_the_uncached_loss(staged_runs, micro_data, tmp_path):
    """Stage 3 prefills every training frame once (task.prepare) and its loss then reads the pooled
    visual vectors from that cache: the same loss as running the frozen VLM in the step, without it."""
    root, _ = staged_runs
    config = resolve_config("tiny", Stage.PLANNING_HEAD,
                            [*OVERFIT, f"init_from={root / 's2'}", "meta_action_source=ground_truth"])
    task = build_occvla_task(config, None, micro_data["prepared"])
    model = task.model.eval()  # no visual dropout: both losses are deterministic
    batch = task.collate([task.train_dataset[i] for i in range(len(task.train_dataset))])
    with one_thread(), torch.no_grad():
        uncached = task.loss_fn(model, batch)  # before prepare(): the VLM runs in the loss
        task.prepare(model, torch.device("cpu"), tmp_path)
        real_prefill = model.prefill
        model.prefill = None  # a step must not run the VLM any more
        try:
            cached = task.loss_fn(model, batch)
        finally:
            model.prefill = real_prefill
        assert torch.allclose(cached.total, uncached.total, rtol=1e-5, atol=1e-6), (cached.total, uncached.total)
        assert torch.allclose(cached.terms["plan"], uncached.terms["plan"], rtol=1e-5, atol=1e-6)
        # A batch with a frame the cache does not hold (validation's) runs the VLM as before.
        val_batch = task.collate([task.val_dataset[0]])
        assert torch.isfinite(task.loss_fn(model, val_batch).total)


def test_fsdp2_two_processes_train_the_tiny_preset_like_one_process(staged_runs, micro_data, tmp_path):
    """FSDP2 (per-part units, sharded over 2 gloo processes) against one process with the same global
    batch. One process equals 2-process DDP bit for bit (test_vqvae_training.py), so this is also
    FSDP2 == DDP (measured: 0.0 between them here too). FSDP2's reduce-scatter is not bit-identical to
    an all-reduce; Adam turns such rounding-level gradient differences into weight differences of up to
    ~lr * 1e-2 where a gradient is near zero (the zero-initialised adapter up-projections: measured
    1.35e-6 at lr 1e-4), hence the small lr and the 1e-5 bound on weights."""
    root, _ = staged_runs
    # Global batch 4 of single samples: 4 accumulated on one process, 2 per FSDP2 process (the
    # no-gradient-sync micro-batches are exercised); CoT + description items give 6 to draw from.
    overrides = ["global_batch_size=4", "micro_batch_size=1", "optim.warmup_steps=1", "val_batches=0",
                 "text_tasks=[cot,description]", "max_steps=2", "checkpoint_every=2", "optim.lr=1e-4",
                 f"init_from={root / 's1'}", f"vqvae_from={root / 'vqvae'}"]
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, overrides)
    with one_thread():
        train(config, functools.partial(build_task, data=micro_data["prepared"]), tmp_path / "single", progress=False)
    run_cli(cli_args("tiny", "2", micro_data["prepared"], tmp_path / "fsdp", [*overrides, "parallel.strategy=fsdp2"]), nproc=2)
    ref, fsdp = train_losses(tmp_path / "single"), train_losses(tmp_path / "fsdp")
    assert ref.keys() == fsdp.keys() == {1, 2}
    assert max(abs(ref[s] - fsdp[s]) for s in ref) <= 1e-6
    assert max_abs_diff(load_model_weights(tmp_path / "single"), load_model_weights(tmp_path / "fsdp")) <= 1e-5


def test_build_model_refuses_a_vqvae_checkpoint_that_is_not_one(staged_runs, micro_data):
    root, _ = staged_runs
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"vqvae_from={root / 's1'}"])
    from occvla.data.tokenizer import load_tokenizer

    tokenizer = load_tokenizer(micro_data["prepared"] / "train" / "tokenizer")
    with pytest.raises(ValueError, match="vqvae_from must be a scene VQ-VAE run"):
        build_model(config, tokenizer)


def test_occ_stream_from_starts_stage_2_from_a_trained_stream_over_init_froms_vlm(staged_runs, micro_data):
    from occvla.data.tokenizer import load_tokenizer
    from occvla.models.checkpoint import load_model_weights

    root, _ = staged_runs
    tokenizer = load_tokenizer(micro_data["prepared"] / "train" / "tokenizer")
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"init_from={root / 's1'}", f"vqvae_from={root / 'vqvae'}",
                                                              f"occ_stream_from={root / 's2'}"])
    model, _ = build_model(config, tokenizer)
    stage1, stage2 = load_model_weights(root / "s1"), load_model_weights(root / "s2")
    state = model.state_dict()
    stream = [k for k in state if k.startswith("stream.") or (k.startswith("occ_head.") and ".decoder." not in k
                                                                  and not k.startswith("occ_head.decoder."))]
    stream = [k for k in stream if k in dict(model.named_parameters())]
    assert stream and all(torch.equal(state[k], stage2[k]) for k in stream)
    assert not all(torch.equal(stage1[k], stage2[k]) for k in stream)  # stage 2 trained them: the load shows
    vlm = [k for k in state if k.startswith("backbone.")][:20]
    assert all(torch.equal(state[k], stage1[k]) for k in vlm)


def test_occ_stream_from_refuses_a_checkpoint_without_a_fitting_stream_and_other_stages(staged_runs, micro_data):
    from occvla.data.tokenizer import load_tokenizer

    root, _ = staged_runs
    tokenizer = load_tokenizer(micro_data["prepared"] / "train" / "tokenizer")
    config = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"init_from={root / 's1'}",
                                                              f"occ_stream_from={root / 'vqvae'}"])
    with pytest.raises(ValueError, match="occ_stream_from holds no 'stream"):
        build_model(config, tokenizer)
    with pytest.raises(ValueError, match="occ_stream_from starts stage 2's occupancy stream"):
        resolve_config("tiny", Stage.DRIVING_FINETUNE, [f"occ_stream_from={root / 's2'}"])


# Exact resume, as test_vqvae_training.py pins it for the VQ-VAE, at the smallest size that shows it: 2
# steps, a checkpoint after each, every process killed while rank 0 writes step 2's manifest. What the
# killed run had reached (its logged steps 1-2 and step 2's complete weights, snapshotted just before the
# kill) is the uninterrupted run; the resume recomputes step 2 from step 1's checkpoint (weights,
# optimizer, schedule, every rank's RNG, data position) and must give it bit for bit. Global batch 2 of
# single samples from 6 CoT + description items, so step 2 draws other items than step 1.
RESUME_STEPS = 2
_UNTIMED = ("samples_per_s",)


def _resume_overrides(stage: str, root: Path) -> list[str]:
    common = ["global_batch_size=2", "micro_batch_size=1", "optim.warmup_steps=1", "val_batches=0",
              "text_tasks=[cot,description]", f"max_steps={RESUME_STEPS}", "checkpoint_every=1", "optim.lr=1e-3"]
    return common if stage == "1" else [*common, f"init_from={root / 's1'}", f"vqvae_from={root / 'vqvae'}"]


def _logged(run_dir: Path) -> dict[int, dict]:
    return {r["step"]: {k: v for k, v in r.items() if k not in _UNTIMED} for r in read_metrics(run_dir, "train")}


@pytest.mark.slow
def test_sigkill_while_saving_then_resume_reproduces_stages_1_and_2_exactly_on_1_and_2_processes(
        staged_runs, micro_data, tmp_path):
    root, _ = staged_runs
    cases = []
    for stage in ("1", "2"):
        for nproc in (1, 2):
            case_dir = tmp_path / f"stage{stage}_{nproc}proc"
            cases.append({"nproc": nproc, "kill_step": RESUME_STEPS, "snapshot": str(case_dir / "uninterrupted"),
                          "resumed_from": str(case_dir / "resumed_from.txt"),
                          "cli": cli_args("tiny", stage, micro_data["prepared"], case_dir / "run",
                                          _resume_overrides(stage, root))})
    # All eight attempts (4 cases x killed, resumed) are forked from one process: see fork_launcher.py.
    (tmp_path / "cases.json").write_text(json.dumps(cases))
    launched = subprocess.run([sys.executable, str(FORK_LAUNCHER), str(tmp_path / "cases.json")], env=subprocess_env(),
                              capture_output=True, text=True, timeout=400)
    assert launched.returncode == 0, launched.stderr[-4000:]
    statuses = json.loads(launched.stdout.strip().splitlines()[-1])
    for case, status in zip(cases, statuses, strict=True):
        snapshot = Path(case["snapshot"])
        name, out = snapshot.parent.name, snapshot.parent / "run"
        assert status["killed"][0] == -signal.SIGKILL and status["resumed"] == [0] * case["nproc"], (name, status,
                                                                                                      launched.stderr[-4000:])
        assert Path(case["resumed_from"]).read_text().split() == ["1"], name  # from step 1, not from scratch
        reference, resumed = _logged(snapshot), _logged(out)
        assert sorted(reference) == list(range(1, RESUME_STEPS + 1)), name
        assert resumed == reference, name  # every logged number of every step, exactly (grad_norm, lr, terms)
        assert max_abs_diff(final_weights(out), load_file(str(snapshot / MODEL_FILE))) == 0.0, name
