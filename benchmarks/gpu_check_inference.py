"""The inference measurements of `gpu_check.py` (issue 23, item 2): the card's limits, the zero-overhead
ratios and one frame's latency against its physical limit. Imported by gpu_check.py; no CLI of its own.

Timing: CUDA events on CUDA (the time between two events on the stream, host syncs of `generate`
included, since the call waits for them), time.perf_counter on the CPU; every measurement is a list of
interleaved repeats (A, B, A, B, ...) after one warm-up call of each, reported as median, min and max.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode
from transformers import PaliGemmaForConditionalGeneration

from occvla.data.tokenizer import build_tiny_tokenizer
from occvla.models.config import AdapterConfig, AdapterKind, OccVLAConfig
from occvla.models.occvla import OccVLA, position_ids_from_mask

# The dense reference and the random batch builder are test oracles (tests/support/, kept out of the
# occvla package): put the repository's tests/ folder on sys.path to import them as `support.*`.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support.joint_reference import dense_joint_forward  # noqa: E402
from support.random_batch import random_driving_batch  # noqa: E402

# ---- timing -------------------------------------------------------------------------------------


def timer(device: torch.device) -> Callable[[Callable[[], object]], float]:
    """Seconds one call of `fn` takes: CUDA events on CUDA, perf_counter on the CPU."""
    if device.type == "cuda":

        def cuda_time(fn: Callable[[], object]) -> float:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            return start.elapsed_time(end) / 1e3

        return cuda_time

    def cpu_time(fn: Callable[[], object]) -> float:
        start = time.perf_counter()
        fn()
        return time.perf_counter() - start

    return cpu_time


def interleaved(fns: dict[str, Callable[[], object]], repeats: int, device: torch.device) -> dict[str, list[float]]:
    measure = timer(device)
    for fn in fns.values():  # warm-up: allocator, cuBLAS handles, first-call paths
        measure(fn)
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(measure(fn))
    return samples


def stats(samples: list[float]) -> dict:
    return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples),
            "samples_s": samples}


def ratio(ours: list[float], baseline: list[float]) -> dict:
    """Median over median, and the range of the repeat-by-repeat ratios (the spread)."""
    paired = [a / b for a, b in zip(ours, baseline, strict=True)]
    return {"ratio": statistics.median(ours) / statistics.median(baseline), "paired_min": min(paired),
            "paired_max": max(paired), "ours": stats(ours), "baseline": stats(baseline)}


# ---- the card's limits --------------------------------------------------------------------------


def device_limits(device: torch.device, dtype: torch.dtype, matmul_n: int, copy_mib: int, repeats: int) -> dict:
    """Matmul rate at `dtype` (2 n^3 FLOP per n x n product) and memory bandwidth (a device-to-device
    copy, bytes read + written), the two numbers the frame's physical limit is built from."""
    gen = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(matmul_n, matmul_n, device=device, dtype=dtype, generator=gen)
    b = torch.randn(matmul_n, matmul_n, device=device, dtype=dtype, generator=gen)
    src = torch.empty(copy_mib * 2**20, device=device, dtype=torch.uint8).fill_(1)
    dst = torch.empty_like(src)
    t = interleaved({"matmul": lambda: a @ b, "copy": lambda: dst.copy_(src)}, repeats, device)
    matmul_s, copy_s = statistics.median(t["matmul"]), statistics.median(t["copy"])
    return {
        "dtype": str(dtype).removeprefix("torch."),
        "matmul_n": matmul_n,
        "matmul_tflops": 2 * matmul_n**3 / matmul_s / 1e12,
        "matmul": stats(t["matmul"]),
        "copy_bytes": 2 * src.numel(),
        "bandwidth_gb_s": 2 * src.numel() / copy_s / 1e9,
        "copy": stats(t["copy"]),
    }


# ---- models -------------------------------------------------------------------------------------


class IdText:
    """Decodes token ids as their numbers. The 3B vocabulary has no tokenizer on the GPU machine (no
    network, random weights): predict() only needs `decode` to hand text to the meta-action parser, which
    then flags every row unparsed; the ids, the generation and the planning head are unchanged."""

    def decode(self, ids, skip_special_tokens: bool = True) -> str:
        return " ".join(str(int(i)) for i in ids)


def inference_config(base: OccVLAConfig, adapters: AdapterKind, tiny_vocab: bool) -> tuple[OccVLAConfig, object]:
    """(config, decoder). The tiny presets get a real tiny tokenizer (its ids replace the preset's)."""
    config = dataclasses.replace(base, adapters=AdapterConfig(kind=adapters))
    if not tiny_vocab:
        return config, IdText()
    tokenizer = build_tiny_tokenizer(["Meta action: decelerate, turn left. A car waits at the crossing ahead."])
    return config.with_tokenizer(tokenizer), tokenizer


def build_pair(config: OccVLAConfig, decoder, device: torch.device,
               dtype: torch.dtype) -> tuple[OccVLA, PaliGemmaForConditionalGeneration]:
    """OccVLA and a stock PaliGemmaForConditionalGeneration holding the same backbone weights, in eval."""
    torch.manual_seed(0)
    with device:
        model = OccVLA(config).to(dtype).eval().attach_tokenizer(decoder)
        stock = PaliGemmaForConditionalGeneration(config.backbone.to_hf_config()).to(dtype).eval()
    stock.load_state_dict(model.backbone.state_dict())
    return model, stock


def observation(config: OccVLAConfig, batch: int, device: torch.device, text_tokens: int | None = None):
    """A random DrivingBatch on `device`: rows of different prompt lengths (left padding) by default."""
    lengths = None
    if text_tokens is not None:
        half = text_tokens // 2
        lengths = dict(prompt_lengths=(half,) * batch, target_lengths=(text_tokens - half,) * batch)
    return random_driving_batch(config, batch_size=batch, **(lengths or {})).to(device)


def new_tokens(model: OccVLA, obs, max_new_tokens: int) -> int:
    """How many tokens greedy generation writes for this observation (random weights may stop at <eos>)."""
    out = model.backbone.generate(**model.generate_inputs(obs, max_new_tokens))
    return int(out.shape[1] - obs.prompt_ids_BP.shape[1])


# ---- item 2: the zero-overhead ratios -----------------------------------------------------------


@torch.no_grad()
def predict_vs_generate(model: OccVLA, stock, config: OccVLAConfig, batches: tuple[int, ...], tokens: int,
                        repeats: int, device: torch.device, log) -> list[dict]:
    out = []
    for b in batches:
        batch = observation(config, b, device)
        obs = batch.observation
        inputs = model.generate_inputs(obs, tokens)
        t = interleaved({"stock": lambda inputs=inputs: stock.generate(**inputs),
                         "predict": lambda obs=obs: model.predict(obs, max_new_tokens=tokens)}, repeats, device)
        out.append({**ratio(t["predict"], t["stock"]), "batch": b, "new_tokens": new_tokens(model, obs, tokens)})
        log(f"  predict / stock generate, batch {b}, {out[-1]['new_tokens']} new tokens: {out[-1]['ratio']:.3f} "
            f"({statistics.median(t['predict']) * 1e3:.1f} vs {statistics.median(t['stock']) * 1e3:.1f} ms)")
    return out


@torch.no_grad()
def occupancy_vs_prefill(model: OccVLA, config: OccVLAConfig, repeats: int, device: torch.device) -> dict:
    obs = observation(config, 1, device).observation
    cache = model.prefill(obs).cache
    t = interleaved({
        "occupancy": lambda: model.occ_head(model.occupancy_from_cache(cache, obs.prompt_ids_BP, obs.prompt_mask_BP)),
        "prefill": lambda: model.prefill(obs),
    }, repeats, device)
    return {**ratio(t["occupancy"], t["prefill"]), "batch": 1}


@torch.no_grad()
def stream_vs_dense(model: OccVLA, config: OccVLAConfig, text_tokens: int, repeats: int, device: torch.device) -> dict:
    """Our text forward + the stream on its cache vs the dense [image + text | queries] sequence under one
    mask (tests/support/joint_reference.py), one forward each, at the preset's token counts (the paper's
    at paligemma2-3b-224: 6 x 256 image tokens, 625 queries; ~200 text tokens there)."""
    batch = observation(config, 1, device, text_tokens=text_tokens)
    obs, targets = batch.observation, batch.targets
    pixels = model._pixel_values(obs)
    positions = position_ids_from_mask(targets.attention_mask_BL)

    def ours():
        out = model.joint_forward(obs, targets, with_occupancy=False)
        return model.occupancy_from_cache(out.cache, targets.input_ids_BL, targets.attention_mask_BL)

    def dense():
        return dense_joint_forward(model.backbone, model.stream, targets.input_ids_BL, pixels,
                                   targets.attention_mask_BL, targets.token_type_ids_BL, positions)

    t = interleaved({"ours": ours, "dense": dense}, repeats, device)
    n_img = config.backbone.num_image_tokens
    return {**ratio(t["ours"], t["dense"]), "image_tokens": n_img, "queries": config.num_queries,
            "text_tokens": int(targets.input_ids_BL.shape[1] - n_img)}


# ---- item 2: one frame against its physical limit -----------------------------------------------


def decode_weight_bytes(model: OccVLA) -> int:
    """Weight bytes every generated token reads: the Gemma2 decoder and the (tied) output projection;
    the vision tower and the projector run in the prefill only."""
    return sum(p.numel() * p.element_size() for p in model.language_model.parameters())


def kv_bytes_per_token(config: OccVLAConfig, context: int, element_size: int) -> int:
    """K/V bytes one generated token reads from the cache at `context` tokens (every layer at full
    length: an upper bound, Gemma2's local layers read at most their window)."""
    bb = config.backbone
    return element_size * 2 * bb.text_num_layers * bb.text_num_kv_heads * bb.text_head_dim * context


@torch.no_grad()
def frame_latency(model: OccVLA, config: OccVLAConfig, limits: dict, cot_tokens: int, repeats: int,
                  device: torch.device) -> dict:
    """One frame (batch 1, every view): prefill + a `cot_tokens` chain of thought + the planning head
    (= predict without occupancy), beside prefill FLOPs / matmul rate + per token weight bytes / bandwidth."""
    obs = observation(config, 1, device).observation
    with FlopCounterMode(display=False) as counter:
        model.prefill(obs)
    prefill_flops = counter.get_total_flops()
    t = interleaved({"frame": lambda: model.predict(obs, max_new_tokens=cot_tokens),
                     "prefill": lambda: model.prefill(obs)}, repeats, device)
    n_new = new_tokens(model, obs, cot_tokens)
    weight_bytes = decode_weight_bytes(model)
    if limits["dtype"] != str(model.backbone.dtype).removeprefix("torch."):
        raise ValueError(f"the limits were measured at {limits['dtype']}, the model runs at {model.backbone.dtype}")
    prefill_limit = prefill_flops / (limits["matmul_tflops"] * 1e12)
    token_limit = weight_bytes / (limits["bandwidth_gb_s"] * 1e9)
    limit = prefill_limit + n_new * token_limit
    frame_s, prefill_s = statistics.median(t["frame"]), statistics.median(t["prefill"])
    per_token = (frame_s - prefill_s) / max(n_new, 1)
    return {
        "frame": stats(t["frame"]),
        "prefill": stats(t["prefill"]),
        "cot_tokens_asked": cot_tokens,
        "new_tokens": n_new,
        "prompt_tokens": int(obs.prompt_ids_BP.shape[1]),
        "prefill_flops": int(prefill_flops),
        "decode_weight_bytes": weight_bytes,
        "kv_bytes_per_token_upper": kv_bytes_per_token(config, int(obs.prompt_ids_BP.shape[1]) + n_new,
                                                       next(model.language_model.parameters()).element_size()),
        "dtype": limits["dtype"],
        "matmul_tflops": limits["matmul_tflops"],
        "bandwidth_gb_s": limits["bandwidth_gb_s"],
        "prefill_limit_s": prefill_limit,
        "decode_limit_s_per_token": token_limit,
        "limit_s": limit,
        "frame_over_limit": frame_s / limit,
        "prefill_over_limit": prefill_s / prefill_limit,
        "decode_s_per_token": per_token,
        "decode_over_limit": per_token / token_limit,
        "attn_implementation": config.backbone.attn_implementation.value,
    }
