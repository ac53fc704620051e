"""The base's check slice (issue 13): a small held-out world, measured the way the trainings validate.

  python -m occvla.experiments.base_check --base base/tiny-synthetic

rewrites BASE/check_slice.json and the card's "Check on a held-out slice" section (nothing else) from:

  slice    `occvla synth` of a world the base never trained on (CheckSlice: seed, scenes x frames, px,
           one worker), both splits prepared with `--tokenizer-from BASE` (the base's vocabulary)
  VQ-VAE   BASE/vqvae loaded through the checkpoint loader `vqvae_from` uses, its reconstruction scored
           by the VQ-VAE stage's own validation metric (mIoU / car IoU inside the camera mask) on every
           frame of the slice
  VLM      the model stage 1 builds from `backbone_dir=BASE` (its own task builder: same model, same
           items), its teacher-forced text cross-entropy averaged over every target token of the
           slice's stage-1 items (descriptions, QA, CoT; each once, as validation lists them); and
           its generated chain of thought (greedy, as `predict` writes it) on every CoT item: how
           often the History line copies the prompt's past action, how often the meta action is
           right (both parts), and how many distinct meta actions it says

All on the CPU in float32, batches in dataset order: the numbers follow from the base and the slice
(up to float summation order), so tests/experiments/test_base.py can recompute and compare them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Subset

from occvla.atomic_write import write_text_atomic
from occvla.data.cot import history_line
from occvla.data.dataset_options import TextTask
from occvla.data.prepare import SPLITS, PrepareConfig, PrepareSources, prepare_split
from occvla.data.tokenizer import IGNORE_INDEX
from occvla.models.checkpoint import load_model_weights, load_state_strict, resolve_checkpoint
from occvla.models.config_io import MODEL_CONFIG_FILE
from occvla.models.presets import ModelPreset
from occvla.models.stage import Stage
from occvla.sim.synth import SynthConfig, synthesize
from occvla.train.config import TrainConfig
from occvla.train.distributed import DistInfo
from occvla.train.occvla_task import build_occvla_task
from occvla.train.stages import named_config
from occvla.train.task import StageTask
from occvla.train.vqvae_task import build_vqvae_task

CHECK_FILE = "check_slice.json"
CARD_FILE = "README.md"
SECTION_TITLE = "## Check on a held-out slice"
VQVAE_DIR = "vqvae"
# The stage-1 recipe the base is the start of (the card: it loads into the `tiny` preset).
STAGE1_PRESET = ModelPreset.TINY
BATCH_SIZE = 4  # frames (VQ-VAE) or text items (VLM) per forward; the means do not depend on it
_CPU = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))


@dataclass(frozen=True)
class CheckSlice:
    """The held-out world. The shipped base's world is seed 2026, so no scene of seed 2027 was trained on."""

    seed: int = 2027
    scenes: int = 2
    frames_per_scene: int = 14  # 8 labelled (CoT) frames per scene: 6 of a scene's last frames lack the 3 s future
    image_size: int = 112
    # the base's own world version (a base trained on the causal world is checked on it); a
    # check_slice.json written before the field existed is version 1's
    world_version: int = 1


HELD_OUT = CheckSlice()


@dataclass(frozen=True)
class CheckNumbers:
    slice: CheckSlice
    occ_frames: int
    occ_miou_pct: float
    occ_iou_car_pct: float
    occ_geometric_iou_pct: float
    text_items: int
    text_tokens: int
    text_loss: float  # mean next-token cross-entropy (nats) over the `text_tokens` target tokens
    cot_items: int
    # None on a slice without CoT items (every frame lacks the 3 s future a meta-action label needs)
    history_copy_pct: float | None  # generated History line == the target's (the prompt's past action)
    meta_both_right_pct: float | None  # generated meta action == the label, both parts
    distinct_meta_actions: int


def prepare_slice(check: CheckSlice, tokenizer_from: Path, work: Path) -> Path:
    """WORK/world (synthesised) and WORK/prepared/{train,val} (tokenized with `tokenizer_from`);
    returns WORK/prepared."""
    world, prepared = Path(work) / "world", Path(work) / "prepared"
    synthesize(SynthConfig(out=world, scenes=check.scenes, frames_per_scene=check.frames_per_scene,
                           image_size=check.image_size, seed=check.seed, workers=1,
                           world_version=check.world_version), progress=False)
    for split in SPLITS:
        prepare_split(PrepareSources.synthetic(world), split, prepared / split, PrepareConfig(workers=1),
                      tokenizer_from=Path(tokenizer_from))
    return prepared


def _every_item(task: StageTask) -> Dataset:
    return ConcatDataset([d for d in (task.train_dataset, task.val_dataset) if d is not None])


def _batches(task: StageTask, max_items: int | None = None):
    items = _every_item(task)
    if max_items is not None:
        items = Subset(items, range(min(max_items, len(items))))
    return DataLoader(items, batch_size=BATCH_SIZE, shuffle=False, collate_fn=task.collate)


@torch.no_grad()
def vqvae_reconstruction(vqvae_run: Path, prepared: Path) -> tuple[int, dict[str, float]]:
    """(frames, the VQ-VAE validation's scalars: occ_miou_pct, occ_iou_car_pct, ...) on every frame."""
    checkpoint = resolve_checkpoint(Path(vqvae_run))
    config = TrainConfig(stage=Stage.VQVAE, model_config=str(checkpoint / MODEL_CONFIG_FILE))
    task = build_vqvae_task(config, _CPU, prepared)
    load_state_strict(task.model, load_model_weights(checkpoint), source=str(checkpoint))
    task.model.eval()
    (metric,) = task.make_val_metrics()
    for batch in _batches(task):
        metric.update(batch, task.model)
    return len(_every_item(task)), metric.compute()


def stage1_config(backbone_dir: Path | None) -> TrainConfig:
    """Stage 1 of the `tiny` recipe from `backbone_dir` (None: random-initialised), each item listed once
    and weighed once."""
    # Unweighted (cot_action_loss_weight 1): the text loss is the plain token mean, as validation's.
    return replace(named_config(STAGE1_PRESET.value, Stage.DRIVING_FINETUNE), text_task_repeats=(),
                   cot_action_loss_weight=1.0, backbone_dir=None if backbone_dir is None else str(backbone_dir))


def stage1_task(prepared: Path, backbone_dir: Path | None) -> StageTask:
    """Stage 1's task on the slice (model from `backbone_dir`, every item once), the model in eval mode."""
    task = build_occvla_task(stage1_config(backbone_dir), _CPU, prepared)
    task.model.eval()
    return task


@torch.no_grad()
def text_loss(task: StageTask, max_items: int | None = None) -> tuple[int, int, float]:
    """(items, target tokens, mean token cross-entropy) of stage 1's model and loss on every item (the
    first `max_items` in dataset order, when given)."""
    summed, tokens, items = 0.0, 0, 0
    for batch in _batches(task, max_items):
        # The loss is a mean over the batch's target tokens: weighted back to a sum over the slice.
        count = int((batch.targets.labels_BL != IGNORE_INDEX).sum())
        summed += float(task.loss_fn(task.model, batch).total) * count
        tokens += count
        items += batch.targets.labels_BL.shape[0]
    return items, tokens, summed / tokens


@torch.no_grad()
def cot_generation(task: StageTask) -> tuple[int, float | None, float | None, int]:
    """(CoT items, History-copy %, meta-action both-right %, distinct meta actions) of stage 1's model
    generating every CoT item of the slice."""
    items = _every_item(task)
    cot = [i for i in range(len(items)) if items[i].task == TextTask.COT.value]
    copied = right = 0
    actions = set()
    for start in range(0, len(cot), BATCH_SIZE):
        samples = [items[i] for i in cot[start:start + BATCH_SIZE]]
        prediction = task.model.predict(task.collate(samples).observation, with_occupancy=False)
        for sample, text, action in zip(samples, prediction.texts, prediction.meta_actions, strict=True):
            copied += history_line(text) == history_line(sample.target_text)
            right += (int(action.velocity), int(action.direction)) == (sample.meta_velocity, sample.meta_direction)
            actions.add(action.joint_id)
    if not cot:
        return 0, None, None, 0
    return len(cot), 100.0 * copied / len(cot), 100.0 * right / len(cot), len(actions)


def measure(base: Path, check: CheckSlice = HELD_OUT, work: Path | None = None) -> CheckNumbers:
    """The check numbers of base folder `base` (the slice is written under `work`, else a temp folder)."""
    if work is None:
        with tempfile.TemporaryDirectory(prefix="occvla-check-") as tmp:
            return measure(base, check, Path(tmp))
    return measure_prepared(base, check, prepare_slice(check, base, work))


def measure_prepared(base: Path, check: CheckSlice, prepared: Path) -> CheckNumbers:
    """`measure` on the slice `check` already prepared (prepare_slice's output) at `prepared`."""
    base = Path(base)
    frames, occ = vqvae_reconstruction(base / VQVAE_DIR, prepared)
    task = stage1_task(prepared, base)
    items, tokens, loss = text_loss(task)
    cot_items, copy_pct, right_pct, distinct = cot_generation(task)
    return CheckNumbers(slice=check, occ_frames=frames, occ_miou_pct=occ["occ_miou_pct"],
                        occ_iou_car_pct=occ["occ_iou_car_pct"], occ_geometric_iou_pct=occ["occ_geometric_iou_pct"],
                        text_items=items, text_tokens=tokens, text_loss=loss, cot_items=cot_items,
                        history_copy_pct=copy_pct, meta_both_right_pct=right_pct, distinct_meta_actions=distinct)


def write_numbers(path: Path, numbers: CheckNumbers) -> Path:
    return write_text_atomic(Path(path), json.dumps(asdict(numbers), indent=1) + "\n")


def read_numbers(path: Path) -> CheckNumbers:
    data = json.loads(Path(path).read_text())
    return CheckNumbers(**{**data, "slice": CheckSlice(**data["slice"])})


def _cot_text(numbers: CheckNumbers) -> str:
    if numbers.cot_items == 0:
        return "no CoT item in the slice (no frame has the 3 s future a meta-action label needs)"
    return (f"its generated\n  chain of thought on the {numbers.cot_items} CoT items: History line = the prompt's past action on\n"
            f"  {numbers.history_copy_pct:.1f} %, meta action both-right {numbers.meta_both_right_pct:.1f} %, "
            f"{numbers.distinct_meta_actions} distinct meta actions said")


def card_section(numbers: CheckNumbers, base: Path) -> str:
    """The card's section stating `numbers` (`base`: the folder's path as the card's commands name it)."""
    s, where = numbers.slice, Path(base).as_posix()
    return f"""{SECTION_TITLE}

A world the base never trained on, prepared with the base's vocabulary, measured on the CPU in float32
(`{CHECK_FILE}` holds the numbers and the slice's definition):

```bash
occvla synth --out WORLD --seed {s.seed} --scenes {s.scenes} --frames-per-scene {s.frames_per_scene} --image-size {s.image_size} --workers 1 --world-version {s.world_version}
occvla prepare --synthetic WORLD --split train --out SLICE/train --tokenizer-from {where}
occvla prepare --synthetic WORLD --split val --out SLICE/val --tokenizer-from {where}
```

- **VQ-VAE** (`{where}/{VQVAE_DIR}`, loaded as `vqvae_from` loads it): its reconstruction inside the camera
  mask, scored by the VQ-VAE validation's metric over all {numbers.occ_frames} frames of both splits:
  mIoU {numbers.occ_miou_pct:.2f} %, car IoU {numbers.occ_iou_car_pct:.2f} %, geometric IoU {numbers.occ_geometric_iou_pct:.2f} %
- **VLM** (the model stage 1 of the `{STAGE1_PRESET.value}` recipe builds from `backbone_dir={where}`):
  text loss {numbers.text_loss:.4f}, teacher-forced: the mean cross-entropy over the {numbers.text_tokens} target tokens
  of the {numbers.text_items} stage-1 items of both splits (descriptions, QA and CoT, each once); {_cot_text(numbers)}

`tests/experiments/test_base.py` recomputes these and compares; this section and `{CHECK_FILE}` (nothing
else) are rewritten by

```bash
python -m occvla.experiments.base_check --base {where}
```
"""


def with_section(card: str, section: str) -> str:
    """`card` with its check section replaced by `section` (inserted before the learning curves if absent)."""
    lines = card.splitlines(keepends=True)
    heads = [i for i, line in enumerate(lines) if line.startswith("## ")]
    own = [i for i in heads if lines[i].rstrip("\n") == SECTION_TITLE]
    if own:
        after = [i for i in heads if i > own[0]]
        start, end = own[0], after[0] if after else len(lines)
    else:
        curves = [i for i in heads if lines[i].startswith("## Learning curves")]
        start = end = curves[0] if curves else len(lines)
    return "".join(lines[:start]) + section + "\n" + "".join(lines[end:])


def refresh(base: Path, card_path: Path | None = None, check: CheckSlice | None = None) -> CheckNumbers:
    """Measure `base` and rewrite only its check_slice.json and its card's check section
    (`card_path`: the folder's path as the card names it; default `base` as given; `check`: default the
    slice its check_slice.json defines, else HELD_OUT)."""
    base = Path(base)
    card = base / CARD_FILE
    if not card.is_file():
        raise FileNotFoundError(f"{card}: no model card (build the folder with occvla.experiments.base_card)")
    if check is None:
        check = read_numbers(base / CHECK_FILE).slice if (base / CHECK_FILE).is_file() else HELD_OUT
    numbers = measure(base, check)
    write_numbers(base / CHECK_FILE, numbers)
    write_text_atomic(card, with_section(card.read_text(), card_section(numbers, card_path or base)))
    return numbers


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occvla.experiments.base_check",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--base", type=Path, required=True, help="a base folder (base_card's output)")
    args = parser.parse_args(argv)
    try:
        numbers = refresh(args.base)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"base_check: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(numbers)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
