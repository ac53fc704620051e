"""Issue 24 item 2: do more view tokens (224-px views, or 8-px patches: 196 tokens per view) learn the
velocity action faster per CPU-minute than the tiny preset's 112 px / 16-px patches (49 per view)? Not a test.

    OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python benchmarks/view_size_curve.py [--budget-cpu-s 120]
    ... --budget-steps 36 --out results/view_size_curve/equal_steps   # the same steps each instead

Results (2-core shared CPU): results/view_size_curve/curve.md (equal CPU), equal_steps/curve.md.

One causal (version 2) world, the same seed and scenes, rendered at 112 and 224 px, prepared with one
tokenizer. Each variant's VLM trains from random weights (the shipped base exists for 112 px only, so no
variant starts from it) on the chains of thought alone with their History and Meta action lines weighted
10x (the recipe that teaches the meta action: configs/pretrain/tiny_vlm_actions.yaml), batch 4, AdamW
1e-3 with a 20-step warmup then constant (a time budget has no last step for a decay to aim at), for the
same budget of this process's CPU seconds (one thread; evaluation excluded), every variant seeing the same
batches in the same order (same seed, same 240 chains). At evenly spaced points
of the budget it scores the val frames that have a meta-action label, teacher-forced (one forward each):
- reasoning velocity: the velocity word after "so the ego vehicle will" (where the chain decides; all
  its tokens the argmax), given the true scene line and causes before it;
- meta velocity: the Meta action line's velocity word (given the reasoning, mostly a copy);
- scene token accuracy: the Scene line's tokens (what the model must read from the views);
- val text loss (unweighted mean over the chain's tokens).
Baselines on the same frames: the majority class and "the velocity of the prompt's past action".
Writes OUT/curve.json and OUT/curve.md atomically.
"""

from __future__ import annotations

import argparse
import json
import random
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from occvla.atomic_write import write_text_atomic
from occvla.core.meta_action import META_ACTION_PREFIX
from occvla.data.cot import ACTION_LINK, SCENE_PREFIX, parse_cot
from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import TextTask
from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.experiments.pipeline import prepare_world, synth_world
from occvla.experiments.pipeline_config import WorldConfig
from occvla.models.config_io import config_to_json, read_occvla_config
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.train.config import OptimConfig
from occvla.train.distributed import DistInfo
from occvla.train.occvla_task import build_occvla_task
from occvla.train.stages import named_config

ROOT = Path(__file__).resolve().parents[1]
# The pretraining's plain PaliGemma2 (no adapters, everything trains): the recipe a from-scratch VLM uses.
PLAIN_MODEL_FILE = ROOT / "configs" / "pretrain" / "tiny_vlm_model.json"
ACTION_WEIGHT = 10.0  # tiny_vlm_actions.yaml's cot_action_loss_weight
WARMUP_STEPS = 20
BATCH = 4
MARK = 2.0  # the label weight that marks a scored span's tokens (a weight no loss here uses)


@dataclass(frozen=True)
class Variant:
    name: str
    preset: str
    image_size: int


# The 112-px variants first: the 224-px world is only rendered and prepared when its variant's turn comes.
VARIANTS = (Variant("a_112px_p16", "tiny", 112), Variant("c_112px_p8", "tiny-p8", 112),
            Variant("b_224px_p16", "tiny-224", 224))


def world_at(work: Path, size: int, scenes: int, frames: int, val_fraction: float, seed: int) -> Path:
    """The same world (seed, scenes) at view size `size`, prepared; every size but 112 with the 112-px
    world's tokenizer (the chains are the same text; one vocabulary keeps the text side identical)."""
    world = WorldConfig(scenes=scenes, frames_per_scene=frames, image_size=size, seed=seed,
                        world_version=2, val_fraction=val_fraction)
    synth_world(work / f"world_{size}", world)
    tokenizer = None if size == 112 else world_at(work, 112, scenes, frames, val_fraction, seed) / "train" / TOKENIZER_DIRNAME
    prepare_world(work / f"world_{size}", work / f"prepared_{size}", tokenizer_from=tokenizer)
    return work / f"prepared_{size}"


def _word_span(text: str, line_prefix: str, before: str) -> tuple[int, int]:
    """Character span of the word after `before` on the line starting with `line_prefix`."""
    start = 0
    for line in text.split("\n"):
        if line.startswith(line_prefix):
            at = line.index(before) + len(before)
            end = at
            while end < len(line) and line[end] not in ",.":
                end += 1
            return start + at, start + end
        start += len(line) + 1
    raise ValueError(f"no {line_prefix!r} line in {text!r}")


def _line_span(text: str, line_prefix: str) -> tuple[int, int]:
    start = 0
    for line in text.split("\n"):
        if line.startswith(line_prefix):
            return start + len(line_prefix), start + len(line)
        start += len(line) + 1
    raise ValueError(f"no {line_prefix!r} line in {text!r}")


@dataclass
class ScoredFrame:
    sample: object
    positions: dict[str, list[int]]  # scored span -> absolute token positions
    velocity: str
    past_velocity: str | None


def scored_frames(val_set: DrivingDataset, stride: int) -> list[ScoredFrame]:
    """Every `stride`-th val frame with a meta-action label, with the token positions of each scored span
    (a stride: an evaluation forward of the 1,176-image-token variants costs ~half a CPU-second a frame)."""
    frames = []
    for i in range(len(val_set)):
        sample = val_set[i]
        if not sample.meta_action_valid:
            continue
        target = sample.target_text
        cot = parse_cot(target)
        spans = {"reasoning_velocity": _word_span(target, "Reasoning:", ACTION_LINK + " "),
                 "meta_velocity": _word_span(target, META_ACTION_PREFIX, META_ACTION_PREFIX + " "),
                 "scene": _line_span(target, SCENE_PREFIX)}
        positions = {}
        for name, span in spans.items():
            text = val_set.processor.encode_training(sample.prompt_text, target, weighted_spans=(span,), span_weight=MARK)
            assert text.input_ids == sample.input_ids, "span marking changed the token ids"
            positions[name] = [p for p, w in enumerate(text.label_weights) if w == MARK]
        frames.append(ScoredFrame(sample, positions, cot.action.velocity.text,
                                  None if cot.history is None else cot.history.velocity.text))
    return frames[::stride]


@torch.no_grad()
def evaluate(model, frames: list[ScoredFrame], collate, n_img: int) -> dict[str, float]:
    model.eval()
    hits = Counter()
    scene_right = scene_total = 0
    loss_sum = loss_n = 0.0
    for start in range(0, len(frames), BATCH):
        chunk = frames[start:start + BATCH]
        batch = collate([f.sample for f in chunk])
        t = batch.targets
        out = model.text_forward(t.input_ids_BL, t.attention_mask_BL, t.token_type_ids_BL,
                                 model._pixel_values(batch.observation), labels_BL=t.labels_BL)
        n_labels = int((t.labels_BL[:, n_img + 1:] >= 0).sum())
        loss_sum += float(out.text_loss) * n_labels
        loss_n += n_labels
        pred = out.text_logits_BKV.argmax(-1)  # logit j predicts the token at n_img + j + 1
        for b, frame in enumerate(chunk):
            for name in ("reasoning_velocity", "meta_velocity"):
                pos = frame.positions[name]
                hits[name] += all(int(pred[b, p - n_img - 1]) == int(t.labels_BL[b, p]) for p in pos)
            for p in frame.positions["scene"]:
                scene_right += int(pred[b, p - n_img - 1]) == int(t.labels_BL[b, p])
                scene_total += 1
    model.train()
    n = len(frames)
    return {"reasoning_velocity_acc": hits["reasoning_velocity"] / n, "meta_velocity_acc": hits["meta_velocity"] / n,
            "scene_token_acc": scene_right / max(scene_total, 1), "val_text_loss": loss_sum / max(loss_n, 1)}


def _seed(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def run_variant(variant: Variant, data: Path, work: Path, budget_s: float, points: int, seed: int,
                val_stride: int, budget_steps: int = 0) -> dict:
    """Train `variant` for `budget_s` CPU seconds (or, with `budget_steps`, that many optimizer steps),
    scoring the val frames at `points` evenly spaced marks of the budget."""
    plain = read_occvla_config(PLAIN_MODEL_FILE)
    model_config = replace(preset(variant.preset), adapters=plain.adapters)
    model_file = work / f"model_{variant.name}.json"
    write_text_atomic(model_file, config_to_json(model_config))
    config = replace(named_config(variant.preset, Stage.DRIVING_FINETUNE), model_config=str(model_file),
                     text_tasks=("cot",), text_task_repeats=(), cot_action_loss_weight=ACTION_WEIGHT,
                     seed=seed, global_batch_size=BATCH, micro_batch_size=BATCH,
                     optim=OptimConfig(lr=1e-3, warmup_steps=WARMUP_STEPS))
    _seed(seed)
    task = build_occvla_task(config, DistInfo(0, 1, 0, torch.device("cpu")), data)
    model = task.model
    model.train()
    backbone = model.config.backbone
    n_img = backbone.num_image_tokens
    val_cfg = DatasetConfig(image_size=backbone.image_size, image_tokens_per_view=backbone.tokens_per_view,
                            occ_grid_xyz=model.config.grid_xyz, tasks=(TextTask.COT,),
                            max_text_length=backbone.max_sequence_length, seed=seed)
    val_set = DrivingDataset(data / "val", val_cfg, load_tokenizer(data / "train" / TOKENIZER_DIRNAME))
    frames = scored_frames(val_set, val_stride)
    params = [p for g in task.param_groups(model) for p in g.params if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.optim.lr, betas=config.optim.betas, eps=config.optim.eps,
                                  weight_decay=config.optim.weight_decay)
    generator = torch.Generator().manual_seed(seed)
    loader = DataLoader(task.train_dataset, batch_size=BATCH, shuffle=True, drop_last=True,
                        collate_fn=task.collate, generator=generator)
    total = budget_steps or budget_s
    marks = [total * (k + 1) / points for k in range(points)]
    curve = []  # untrained: every accuracy ~0 (the smoke run's step-0 evaluation), not spent again
    print(f"{variant.name}: {n_img} image tokens, {len(task.train_dataset)} train items, {len(frames)} scored "
          "val frames", flush=True)
    cpu = wall = 0.0
    step = 0
    losses = []
    while marks:
        for batch in loader:
            c0, w0 = time.process_time(), time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = config.optim.lr * min(1.0, (step + 1) / WARMUP_STEPS)
            loss = model.compute_loss(batch.observation, batch.targets, Stage.DRIVING_FINETUNE).total
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.optim.grad_clip_norm)
            optimizer.step()
            step += 1
            losses.append(float(loss.detach()))
            cpu += time.process_time() - c0
            wall += time.perf_counter() - w0
            if (step if budget_steps else cpu) >= marks[0]:
                marks.pop(0)
                point = {"cpu_s": round(cpu, 1), "wall_s": round(wall, 1), "steps": step,
                         "train_loss_last20": float(np.mean(losses[-20:])),
                         **evaluate(model, frames, task.collate, n_img)}
                curve.append(point)
                print(f"  {variant.name} {point}", flush=True)
                if not marks:
                    break
    labels = [f.velocity for f in frames]
    return {"preset": variant.preset, "image_size": backbone.image_size, "patch_size": backbone.patch_size,
            "tokens_per_view": backbone.tokens_per_view, "image_tokens": n_img,
            "parameters": sum(p.numel() for p in model.parameters()),
            "cpu_s_per_step": cpu / step, "wall_s_per_step": wall / step, "steps": step,
            "scored_val_frames": len(frames), "train_items": len(task.train_dataset), "curve": curve,
            "_labels": labels, "_past": [f.past_velocity for f in frames]}


def _table(result: dict) -> str:
    base = result["baselines"]
    budget = f"{result['budget_steps']} steps" if result["budget_steps"] else f"{result['budget_cpu_s']:.0f} CPU-s"
    lines = [
        "# View size / patch size learning curve (issue 24 item 2)", "",
        f"World: causal (version 2), seed {result['seed']}, {result['scenes']} scenes x {result['frames_per_scene']} "
        f"frames ({result['train_items']} train chains), {result['scored_val_frames']} val frames with a meta-action "
        f"label. Each VLM from random weights, CoT-only with the action lines weighted {ACTION_WEIGHT:g}x, batch "
        f"{BATCH}, {budget} each on {result['machine']}.", "",
        f"Baselines on the same val frames: majority class ({base['majority_class']}) "
        f"{base['majority_share']:.1%}; past action's velocity {base['past_velocity_share']:.1%}.", "",
        "| variant | tokens/view | CPU-s/step | CPU-s | steps | reasoning velocity acc | meta velocity acc "
        "| scene token acc | val text loss |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, v in result["variants"].items():
        for p in v["curve"]:
            lines.append(f"| {name} | {v['tokens_per_view']} | {v['cpu_s_per_step']:.2f} | {p['cpu_s']:.0f} | "
                         f"{p['steps']} | {p['reasoning_velocity_acc']:.1%} | {p['meta_velocity_acc']:.1%} | "
                         f"{p['scene_token_acc']:.1%} | {p['val_text_loss']:.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "view_size_curve")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "view_size_curve")
    ap.add_argument("--budget-cpu-s", type=float, default=120.0, help="training CPU seconds per variant")
    ap.add_argument("--budget-steps", type=int, default=0,
                    help="train each variant this many steps instead (the equal-steps comparison)")
    ap.add_argument("--points", type=int, default=3, help="evaluations, evenly spaced along the budget")
    ap.add_argument("--val-stride", type=int, default=2, help="score every N-th labelled val frame")
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--val-fraction", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=24)
    ap.add_argument("--variants", default=",".join(v.name for v in VARIANTS))
    ap.add_argument("--machine", default="2-core shared CPU, one thread")
    args = ap.parse_args()
    torch.set_num_threads(1)
    chosen = [v for v in VARIANTS if v.name in args.variants.split(",")]
    results = {}
    for variant in chosen:
        data = world_at(args.work, variant.image_size, args.scenes, args.frames, args.val_fraction, args.seed)
        results[variant.name] = run_variant(variant, data, args.work, args.budget_cpu_s, args.points, args.seed,
                                            args.val_stride, args.budget_steps)
    first = next(iter(results.values()))
    labels, past = first.pop("_labels"), first.pop("_past")
    for v in results.values():
        v.pop("_labels", None)
        v.pop("_past", None)
    counts = Counter(labels)
    majority, n_major = counts.most_common(1)[0]
    result = {
        "seed": args.seed, "scenes": args.scenes, "frames_per_scene": args.frames, "world_version": 2,
        "budget_cpu_s": None if args.budget_steps else args.budget_cpu_s,
        "budget_steps": args.budget_steps or None, "machine": args.machine,
        "train_items": first["train_items"],
        "scored_val_frames": len(labels),
        "baselines": {"majority_class": majority, "majority_share": n_major / len(labels),
                      "past_velocity_share": float(np.mean([p == y for p, y in zip(past, labels, strict=True)])),
                      "val_velocity_share": {k: c / len(labels) for k, c in counts.items()}},
        "variants": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "curve.json", json.dumps(result, indent=1))
    write_text_atomic(args.out / "curve.md", _table(result))
    print(_table(result))


if __name__ == "__main__":
    main()
