"""OccVLA network benchmark (CPU): prints the ratios of issue 3 from one run on this machine.

  1. predict() without occupancy / stock PaliGemma `generate` on the same weights and inputs (target
     <= 1.02), with no adapters (the stream machinery alone) and with zero-initialised bottleneck
     adapters (what the adapters themselves cost).
  2. occupancy decode from the prefill cache (stream + occupancy head) / the prefill it rides on.
  3. a joint (stage 2) training step / a text-only (stage 1) training step.
  4. our stream (text forward + cross-attention stream on the cache) / the dense single sequence
     [image + text | queries] under one mask (tests/support/joint_reference.py), at paper-shaped token
     ratios (6 x 256 image tokens, 625 queries, ~200 text tokens), scaled down by each of --scales.
  5. peak memory of one training step (tiny and small), measured in a fresh process as the growth of
     the resident-set high-water mark (VmHWM, reset through /proc/self/clear_refs) over the step.

Timings are the process's CPU time (time.process_time; torch runs one intra-op thread by default here,
so this is compute time, not time spent waiting for a core another job holds on a shared machine),
medians of interleaved repeats (A, B, A, B, ...); [1] also gives the ratio of the fastest runs.
Use --wall for wall-clock time (with --threads > 1 CPU time would add the threads up).
Usage: .venv/bin/python benchmarks/bench_model.py [--repeats 5] [--threads 1] [--scales 4 2] [--only ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from transformers import PaliGemmaForConditionalGeneration

from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.config import AdapterConfig, AdapterKind, OccVLAConfig
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.occvla import OccVLA, position_ids_from_mask
from occvla.models.presets import preset, tiny
from occvla.models.stage import Stage
from occvla.models.trainable import configure_stage

# The dense reference and the random batch builder are test oracles (tests/support/, kept out of the
# occvla package): put the repository's tests/ folder on sys.path to import them as `support.*`.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support.joint_reference import dense_joint_forward  # noqa: E402
from support.random_batch import random_driving_batch  # noqa: E402

PAPER_VIEWS, PAPER_TOKENS_PER_VIEW, PAPER_QUERIES, PAPER_TEXT = 6, 256, 625, 200
BATCH = 2
GENERATE_TOKENS = 32
CLOCK = time.process_time  # --wall switches to time.perf_counter


def print_parameter_counts() -> None:
    with torch.device("meta"):
        model = OccVLA(preset("paligemma2-3b-224"))
    counts = model.parameter_counts()
    print(
        f"[0] paligemma2-3b-224 (meta device): backbone {counts.pop('backbone'):,} parameters; new modules: "
        + ", ".join(f"{k} {v:,}" for k, v in counts.items())
    )


def interleaved_medians(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    return interleaved_times(fns, repeats)[0]


def interleaved_times(
    fns: dict[str, Callable[[], object]], repeats: int
) -> tuple[dict[str, float], dict[str, float]]:
    """(medians, minimums) per function; the minimum is the least disturbed run on a shared CPU."""
    for fn in fns.values():  # warm-up (allocator, first-call paths)
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = CLOCK()
            fn()
            times[name].append(CLOCK() - start)
    return (
        {name: statistics.median(t) for name, t in times.items()},
        {name: min(t) for name, t in times.items()},
    )


def _tokenizer():
    return build_tiny_tokenizer(["Meta action: decelerate, turn left. A car waits at the crossing ahead."])


def bench_predict_vs_generate(repeats: int) -> None:
    tokenizer = _tokenizer()
    for kind in (AdapterKind.NONE, AdapterKind.BOTTLENECK):
        _predict_vs_generate(kind, tokenizer, repeats)


def _predict_vs_generate(kind: AdapterKind, tokenizer, repeats: int) -> None:
    config = dataclasses.replace(tiny().with_tokenizer(tokenizer), adapters=AdapterConfig(kind=kind))
    torch.manual_seed(0)
    model = OccVLA(config).eval().attach_tokenizer(tokenizer)
    stock = PaliGemmaForConditionalGeneration(config.backbone.to_hf_config()).eval()
    stock.load_state_dict(model.backbone.state_dict())
    batch = random_driving_batch(config, batch_size=BATCH)
    inputs = model.generate_inputs(batch.observation, GENERATE_TOKENS)
    with torch.no_grad():
        n_new = stock.generate(**inputs).shape[1] - batch.observation.prompt_ids_BP.shape[1]
        t, fastest = interleaved_times(
            {
                "stock": lambda: stock.generate(**inputs),
                "predict": lambda: model.predict(batch.observation, max_new_tokens=GENERATE_TOKENS),
            },
            2 * repeats,  # cheap calls, small differences: twice the repeats
        )
    print(
        f"[1] predict (no occupancy, adapters={kind.value}) / stock generate: {t['predict'] / t['stock']:.3f} median, "
        f"{fastest['predict'] / fastest['stock']:.3f} fastest"
        f"   ({t['predict'] * 1e3:.1f} ms vs {t['stock'] * 1e3:.1f} ms, batch {BATCH}, {n_new} new tokens)"
    )


def bench_occupancy_and_train_steps(name: str, repeats: int) -> None:
    config = preset(name)
    torch.manual_seed(0)
    model = OccVLA(config)
    batch = random_driving_batch(config, batch_size=BATCH)
    model.eval()
    with torch.no_grad():
        cache_out = model.prefill(batch.observation)
        t = interleaved_medians(
            {
                "prefill": lambda: model.prefill(batch.observation),
                "occupancy": lambda: model.occ_head(
                    model.occupancy_from_cache(cache_out.cache, batch.observation.prompt_ids_BP, batch.observation.prompt_mask_BP)
                ),
                "stream_only": lambda: model.occupancy_from_cache(
                    cache_out.cache, batch.observation.prompt_ids_BP, batch.observation.prompt_mask_BP
                ),
            },
            repeats,
        )
    print(
        f"[2] {name}: occupancy decode from cache / prefill: {t['occupancy'] / t['prefill']:.3f}"
        f"   (stream {t['stream_only'] * 1e3:.1f} ms + head = {t['occupancy'] * 1e3:.1f} ms; prefill {t['prefill'] * 1e3:.1f} ms)"
    )

    model.train()

    def step(stage: Stage) -> Callable[[], None]:
        def run() -> None:
            configure_stage(model, stage)
            model.zero_grad(set_to_none=True)
            model.compute_loss(batch.observation, batch.targets, stage).total.backward()

        return run

    t = interleaved_medians(
        {"text": step(Stage.DRIVING_FINETUNE), "joint": step(Stage.JOINT_OCC_LANGUAGE)}, repeats
    )
    print(
        f"[3] {name}: joint train step / text-only train step: {t['joint'] / t['text']:.3f}"
        f"   ({t['joint'] * 1e3:.0f} ms vs {t['text'] * 1e3:.0f} ms, batch {BATCH}, fwd+bwd)"
    )


def paper_shaped_config(scale: int) -> tuple[OccVLAConfig, int]:
    """Tiny widths, paper token counts divided by `scale`: returns (config, text tokens)."""
    base = tiny()
    tokens_per_view = PAPER_TOKENS_PER_VIEW // scale
    side = int(round(tokens_per_view**0.5))
    patch = 8
    backbone = dataclasses.replace(
        base.backbone,
        patch_size=patch,
        image_size=side * patch,
        sliding_window=4096,
        max_position_embeddings=4096,
    )
    qx = int(round((PAPER_QUERIES / scale) ** 0.5))
    occ_head = OccupancyHeadConfig(
        hidden_size=backbone.text_hidden_size,
        query_grid=(qx, qx),
        patch_size=1,
        latent_dim=base.vqvae.latent_dim,
    )
    # The head is not timed here; a consistent VQ-VAE latent is only needed to build the model.
    vqvae = dataclasses.replace(base.vqvae, grid_xyz=(qx * 4, qx * 4, base.vqvae.grid_xyz[2]))
    config = dataclasses.replace(base, backbone=backbone, occ_head=occ_head, vqvae=vqvae)
    return config, PAPER_TEXT // scale


def bench_stream_vs_dense(scale: int, repeats: int) -> None:
    config, text = paper_shaped_config(scale)
    torch.manual_seed(0)
    model = OccVLA(config).eval()
    half = text // 2
    batch = random_driving_batch(
        config, batch_size=BATCH, prompt_lengths=(half,) * BATCH, target_lengths=(half,) * BATCH
    )
    pixels = model._pixel_values(batch.observation)
    positions = position_ids_from_mask(batch.targets.attention_mask_BL)

    def ours():
        out = model.joint_forward(batch.observation, batch.targets, with_occupancy=False)
        return model.occupancy_from_cache(out.cache, batch.targets.input_ids_BL, batch.targets.attention_mask_BL)

    def dense():
        return dense_joint_forward(
            model.backbone,
            model.stream,
            batch.targets.input_ids_BL,
            pixels,
            batch.targets.attention_mask_BL,
            batch.targets.token_type_ids_BL,
            positions,
        )

    with torch.no_grad():
        t = interleaved_medians({"ours": ours, "dense": dense}, repeats)
    n_img, q, length = config.backbone.num_image_tokens, config.num_queries, batch.targets.input_ids_BL.shape[1]
    print(
        f"[4] stream / dense single sequence (paper ratios / {scale}: {n_img} image, {q} queries, "
        f"{length - n_img} text; width {config.backbone.text_hidden_size} x {config.backbone.text_num_layers} layers): "
        f"{t['ours'] / t['dense']:.3f}   ({t['ours'] * 1e3:.0f} ms vs {t['dense'] * 1e3:.0f} ms)"
    )


def _memory_child(name: str, stage: Stage) -> None:
    config = preset(name)
    torch.manual_seed(0)
    model = OccVLA(config).train()
    batch = random_driving_batch(config, batch_size=BATCH)
    configure_stage(model, stage)
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    before = _status_kb("VmRSS")
    model.compute_loss(batch.observation, batch.targets, stage).total.backward()
    print(json.dumps({"peak_mib": (_status_kb("VmHWM") - before) / 1024}))


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def bench_memory(threads: int) -> None:
    # One fresh process per measurement, and glibc told to mmap every block over 64 KiB (a fixed
    # threshold also stops it from growing): freed tensors then leave the resident set at once, so the
    # high-water growth over the step is the step's peak of live memory, not allocator reuse.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
    for name in ("tiny", "small"):
        mib = {}
        for label, stage in (("stage2", Stage.JOINT_OCC_LANGUAGE), ("stage1", Stage.DRIVING_FINETUNE)):
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--memory-child",
                    f"{name}:{stage.value}",
                    "--threads",
                    str(threads),
                ],
                capture_output=True,
                text=True,
                check=True,
                env=env,
            )
            mib[label] = json.loads(out.stdout.strip().splitlines()[-1])["peak_mib"]
        print(
            f"[5] {name}: peak memory of one train step (batch {BATCH}, fwd+bwd, RSS high-water growth): "
            f"stage 2 {mib['stage2']:.0f} MiB, stage 1 (text only) {mib['stage1']:.0f} MiB"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--scales", type=int, nargs="+", default=[4, 2], help="divide the paper's token counts by these"
    )
    parser.add_argument("--only", choices=["predict", "steps", "stream", "memory"], default=None)
    parser.add_argument("--wall", action="store_true", help="time wall-clock instead of process CPU time")
    parser.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.perf_counter if args.wall else time.process_time
    if args.memory_child:
        name, stage = args.memory_child.split(":")
        _memory_child(name, Stage.parse(stage))
        return
    clock = "wall-clock" if args.wall else "process CPU"
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), CPU, {clock} time, "
        f"medians of {args.repeats} interleaved repeats"
    )
    print_parameter_counts()
    if args.only in (None, "predict"):
        bench_predict_vs_generate(args.repeats)
    if args.only in (None, "steps"):
        for name in ("tiny", "small"):
            bench_occupancy_and_train_steps(name, args.repeats)
    if args.only in (None, "stream"):
        for scale in args.scales:
            bench_stream_vs_dense(scale, args.repeats)
    if args.only in (None, "memory"):
        bench_memory(args.threads)


if __name__ == "__main__":
    main()
