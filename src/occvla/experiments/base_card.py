"""The shipped base (issue 13): the pretraining runs of `benchmarks/pretrain_base.sh` -> one folder.

  python -m occvla.experiments.base_card --root runs/pretrain --out base/tiny-synthetic

    OUT/config.json, model.safetensors   the VLM as a Hugging Face PaliGemma2 (`--set backbone_dir=OUT`)
    OUT/tokenizer.json, ...              its tokenizer (`occvla prepare --tokenizer-from OUT`)
    OUT/vqvae/checkpoints/step_N/        the scene VQ-VAE as a run `--set vqvae_from=OUT/vqvae` accepts
                                         (weights, config.json, trainer.json, manifest; no optimizer or RNG state)
    OUT/vlm_metrics.jsonl, OUT/vqvae/metrics.jsonl   the runs' learning curves, as logged
    OUT/check_slice.json                 the check on a held-out slice (occvla.experiments.base_check)
    OUT/README.md                        the model card: command, world, steps, time, check, curves, validation

Everything is read from ROOT (world/synth_meta.json, prepared/*/summary.json, vlm/, vqvae/, and
vlm_actions/: the VLM's phase 2, which starts from vlm_phase1/, phase 1 exported); nothing is re-derived
from a preset. The exported VLM is phase 2's where ROOT has it, else phase 1's. Phase 1's run may be
absent where phase 2 started from an earlier base folder copied to vlm_phase1/: the card then quotes
that folder's own card line and carries its learning curve. The folder is built under a temporary name and renamed into place, so an
interrupted build leaves the previous one whole. Weights are stored as trained (float32) unless
`--dtype bfloat16` is given.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

from occvla.atomic_write import dir_swapped_in, hidden_temp
from occvla.eval.export_backbone import DTYPES, export_backbone
from occvla.experiments.base_check import (
    CARD_FILE,
    CHECK_FILE,
    HELD_OUT,
    VQVAE_DIR,
    CheckSlice,
    card_section,
    measure,
    write_numbers,
)
from occvla.experiments.base_stream import STREAM_DIR, STREAM_RUN, copy_occupancy_stream
from occvla.experiments.report_paths import portable_path
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    MANIFEST_FILE,
    MODEL_FILE,
    TRAINER_FILE,
    CheckpointError,
    TrainerState,
    fsync_write_text,
    load_model_weights,
    load_state_strict,
    load_trainer_state,
    manifest_text,
    resolve_checkpoint,
    save_weights_file,
    step_dir_name,
    trainer_json,
)
from occvla.models.config_io import MODEL_CONFIG_FILE, config_to_json, read_model_config
from occvla.models.vqvae import SceneVQVAE
from occvla.output_dir import check_replaceable, write_marker

COMMAND = "base-card"  # the name in the folder's marker (occvla/output_dir.py)
METRICS_FILE = "metrics.jsonl"
VLM_METRICS_FILE = "vlm_metrics.jsonl"  # phase 1's learning curve
VLM_ACTIONS_METRICS_FILE = "vlm_actions_metrics.jsonl"  # phase 2's
PHASE1_RUN, PHASE2_RUN = "vlm", "vlm_actions"  # under ROOT
PHASE1_EXPORT = "vlm_phase1"  # phase 1 as a PaliGemma2 directory: phase 2's backbone_dir
MIB = 1 << 20


def read_metrics(run: Path) -> list[dict]:
    path = run / METRICS_FILE
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def training_seconds(run: Path) -> float:
    """Wall seconds the run was alive: first to last TensorBoard event of each process (a resume
    writes a new event file), summed, so interruptions are not counted."""
    total = 0.0
    for events in sorted((run / "tensorboard").glob("events.out.tfevents.*")):
        times = [e.wall_time for e in EventFileLoader(str(events)).Load()]
        if times:
            total += max(times) - min(times)
    return total


def learning_curve(records: list[dict], metrics: tuple[str, ...]) -> list[dict]:
    """One row per validation: the step, the mean train loss since the previous validation, and the
    validation values of `metrics` (those present)."""
    rows, window = [], []
    for rec in records:
        if rec["kind"] == "train":
            window.append(rec["loss"])
        elif rec["kind"] == "val":
            row = {"step": rec["step"], "train loss": sum(window) / len(window) if window else float("nan")}
            row.update({m: rec[m] for m in metrics if m in rec})
            rows.append(row)
            window = []
    return rows


def _table(rows: list[dict]) -> str:
    if not rows:
        return "(no validation yet)\n"
    cols = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(c)) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def copy_vqvae(source: Path, out: Path) -> Path:
    """The VQ-VAE checkpoint `source` as a run folder of its own holding the weights, config.json, its
    trainer.json (what trained it) and the manifest: a released model, not a run. The optimizer and RNG
    state stay behind: they belong to the run, and nothing that takes the base (vqvae_from, init_from)
    reads them. Returns the written checkpoint directory."""
    config = read_model_config(source / MODEL_CONFIG_FILE)
    model = SceneVQVAE(config)
    load_state_strict(model, load_model_weights(source), source=str(source))
    trainer = load_trainer_state(source)
    note = (f"the weights of the VQ-VAE run's {source.name}, without its optimizer and RNG state: "
            f"a start for vqvae_from / init_from, not a run to resume")
    state = TrainerState(step=trainer.step, samples_seen=trainer.samples_seen, world_size=1, schedule={},
                         config={**trainer.config, "note": note})
    step_dir = out / CHECKPOINTS_DIR / step_dir_name(state.step)
    step_dir.mkdir(parents=True)  # inside the base's temporary folder: the whole base is swapped in at once
    save_weights_file(model, step_dir / MODEL_FILE)
    fsync_write_text(step_dir / MODEL_CONFIG_FILE, config_to_json(config))
    fsync_write_text(step_dir / TRAINER_FILE, trainer_json(state))
    fsync_write_text(step_dir / MANIFEST_FILE, manifest_text(step_dir, state.step))
    return step_dir


def _demote_headings(markdown: str) -> str:
    """The notes file's headings one level down, under the card's own section; its title line dropped."""
    lines = markdown.splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join("#" + line if line.startswith("#") else line for line in lines).strip() + "\n"


def _has_checkpoints(run: Path) -> bool:
    return (run / CHECKPOINTS_DIR).is_dir() and any((run / CHECKPOINTS_DIR).iterdir())


def phase1_records(root: Path) -> list[dict]:
    """Phase 1's metrics: its run's, or those the base folder it was exported to carried."""
    if _has_checkpoints(root / PHASE1_RUN):
        return read_metrics(root / PHASE1_RUN)
    carried = root / PHASE1_EXPORT / VLM_METRICS_FILE
    if not carried.is_file():
        raise FileNotFoundError(f"{root}: neither {PHASE1_RUN}/ (phase 1's run) nor {PHASE1_EXPORT}/{VLM_METRICS_FILE}")
    return [json.loads(line) for line in carried.read_text().splitlines() if line.strip()]


def _carried_line(root: Path, name: str, why: str) -> str:
    """The `- **name**:` line of the card of the base folder phase 2 started from (ROOT/vlm_phase1/README.md)."""
    card = root / PHASE1_EXPORT / CARD_FILE
    lines = card.read_text().splitlines() if card.is_file() else []
    prefix = f"- **{name}**: "
    line = next((ln for ln in lines if ln.startswith(prefix)), None)
    if line is None:
        raise FileNotFoundError(f"{card}: {why}, and this card has no '{prefix.strip()}' line")
    return line[len(prefix):]


def _carried_vlm(root: Path) -> str:
    """What the card of the base folder phase 2 started from says of its VLM: its one `VLM` line, or, where
    that base was itself made in two phases (a fine-tune of a base starts from one), both phases' lines."""
    why = f"phase 1 run is not in {root}"
    try:
        return _carried_line(root, "VLM", why)
    except FileNotFoundError as single:
        try:
            phases = [_carried_line(root, f"VLM phase {k}", why) for k in (1, 2)]
        except FileNotFoundError:
            raise FileNotFoundError(f"{single} (nor both '- **VLM phase 1**:' and '- **VLM phase 2**:' lines)") from None
        return f"phase 1: {phases[0]} Then its phase 2: {phases[1]}"


def _has_events(run: Path) -> bool:
    return any((run / "tensorboard").glob("events.out.tfevents.*"))


def _shown(path: str | None) -> str | None:
    return None if path is None else portable_path(path)


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def write_card(root: Path, folder: Path, out: Path, command: str, vlm_ckpt: Path, vq_ckpt: Path, dtype: str,
               notes: str = "", check: str = "") -> str:
    """The model card of `folder` (being built), which will be moved to `out` (the path the card names);
    `notes` (markdown: the choices and the measurements behind them) goes in as its own section, and so
    does `check` (base_check.card_section's), before the learning curves."""
    meta = json.loads((root / "world" / "synth_meta.json").read_text())
    summaries = {s: json.loads((root / "prepared" / s / "summary.json").read_text()) for s in ("train", "val")}
    vq_state = load_trainer_state(vq_ckpt)
    vlm_records, vq_records = phase1_records(root), read_metrics(root / "vqvae")
    vlm_metrics = ("loss", "meta_overall_acc_pct", "meta_velocity_acc_pct", "meta_direction_acc_pct",
                   "meta_unparsed_pct")
    vq_metrics = ("loss", "occ_miou_pct", "occ_geometric_iou_pct", "occ_iou_car_pct")
    vlm_curve, vq_curve = learning_curve(vlm_records, vlm_metrics), learning_curve(vq_records, vq_metrics)
    phase2 = root / PHASE2_RUN if _has_checkpoints(root / PHASE2_RUN) else None
    counts = meta["counts"]
    args = meta["args"]
    shown_out, shown_root = portable_path(out), portable_path(root)  # a card read elsewhere names no machine

    def run_line(name: str, run: Path, state, records: list[dict], metrics: tuple[str, ...]) -> str:
        config = state.config
        seconds = training_seconds(run)
        vals = [r for r in records if r["kind"] == "val"]
        last = ", ".join(f"{k} {_fmt(vals[-1][k])}" for k in metrics if k in vals[-1]) if vals else "none"
        return (f"- **{name}**: step {state.step} of {config['max_steps']} "
                f"({'finished' if state.step >= config['max_steps'] else 'NOT finished: resume the command to continue'}), "
                f"{state.samples_seen} samples, global batch {config['global_batch_size']}, lr {config['optim']['lr']}, "
                f"{seconds / 60:.1f} min of wall time; latest validation (step {vals[-1]['step'] if vals else '-'}): {last}\n")

    if _has_checkpoints(root / PHASE1_RUN):
        phase1_line = run_line("VLM" if phase2 is None else "VLM phase 1", root / PHASE1_RUN,
                               load_trainer_state(resolve_checkpoint(root / PHASE1_RUN)), vlm_records, vlm_metrics)
    else:
        phase1_line = (f"- **VLM phase 1**: its run is not in `{shown_root}`; phase 2 started from "
                       f"`{PHASE1_EXPORT}/`, an earlier base folder, whose card says: "
                       f"{_carried_vlm(root)}\n")
    phase2_line = phase2_curve = ""
    if phase2 is not None:
        phase2_state = load_trainer_state(vlm_ckpt)
        phase2_records = read_metrics(phase2)
        weight = phase2_state.config.get("cot_action_loss_weight", 1.0)
        phase2_line = run_line("VLM phase 2", phase2, phase2_state, phase2_records, vlm_metrics).rstrip("\n") + (
            f"; from phase 1 (`backbone_dir={_shown(phase2_state.config.get('backbone_dir'))}`), text tasks "
            f"{', '.join(phase2_state.config.get('text_tasks') or ['the stage default'])}, the CoT's History and Meta "
            f"action lines weighted {_fmt(float(weight))} in the text loss (`configs/pretrain/tiny_vlm_actions.yaml`)\n")
        phase2_curve = (f"VLM phase 2 (`{VLM_ACTIONS_METRICS_FILE}`; validation unweighted):\n\n"
                        f"{_table(learning_curve(phase2_records, vlm_metrics))}\n")
    phase2_intro = phase2_config = ""
    if phase2 is not None:
        phase2_intro = (" in two phases (the second with the chain of thought's History and Meta action lines "
                        "weighted in the text loss, so that it reads the prompt's past action; see below)")
        phase2_config = " then `configs/pretrain/tiny_vlm_actions.yaml`"
    if _has_events(root / "vqvae"):
        vq_line = run_line("VQ-VAE", root / "vqvae", vq_state, vq_records, vq_metrics)
        if vq_state.config.get("init_from"):  # a fine-tune: the run started from an earlier base's VQ-VAE
            vq_line = vq_line.rstrip("\n") + f"; fine-tuned from `init_from={_shown(vq_state.config['init_from'])}`\n"
    else:  # the weights of an earlier base's VQ-VAE (its vqvae/ folder: no logs of the run that trained it)
        vq_line = (f"- **VQ-VAE**: `{shown_root}/vqvae` holds an earlier base's VQ-VAE, not its run; that "
                   f"base's card says: {_carried_line(root, 'VQ-VAE', 'the VQ-VAE run has no logs in ROOT')}\n")
    stream_line = stream_load = ""
    if _has_checkpoints(root / STREAM_RUN):
        stream_records = read_metrics(root / STREAM_RUN)
        stream_line = run_line("Occupancy stream", root / STREAM_RUN, load_trainer_state(resolve_checkpoint(root / STREAM_RUN)),
                               stream_records, ("loss", "occ_miou_pct", "occ_iou_car_pct")).rstrip("\n") + (
            f"; a stage-2 run (`configs/pretrain/tiny_stream.yaml`) of which `{STREAM_DIR}/` keeps the queries, "
            f"BEV encoding and projector only\n")
        stream_load = f" --set occ_stream_from={shown_out}/{STREAM_DIR}"
    size = _folder_bytes(folder)
    return f"""# tiny-synthetic: the synthetic world's "PaliGemma2" and "OccWorld"

The `tiny` preset's VLM pretrained as a plain PaliGemma2 (no adapters; SigLIP, projector and Gemma2
decoder all trained) on the stage-1 text mixture (descriptions, NuScenes-QA questions, chains of
thought, CoT listed 8 times per frame) of a large synthetic world{phase2_intro}, and the `tiny` preset's
scene VQ-VAE trained on the same world's occupancy. It plays, for the synthetic world, the part that
`google/paligemma2-3b-pt-224` and OccWorld's VQ-VAE play for real nuScenes, and loads through the
same paths:

```bash
occvla prepare --synthetic WORLD --split train --out PREP/train --tokenizer-from {shown_out}
occvla prepare --synthetic WORLD --split val --out PREP/val --tokenizer-from {shown_out}
occvla train --config tiny --stage 1 --data PREP --out RUN1 --set backbone_dir={shown_out}
occvla train --config tiny --stage 2 --data PREP --out RUN2 --set init_from=RUN1 --set vqvae_from={shown_out}/{VQVAE_DIR}{stream_load}
```

The vocabulary is the base's (its config.json), so data must be prepared with its tokenizer.

## How it was made

- Command: `{command}` (re-running it continues the runs where they stopped and rebuilds this folder).
- World: `occvla synth --world-version {args.get('world_version', 1)}`, seed {meta['seed']}, {counts['scenes']} scenes x {args['frames_per_scene']} frames
  ({counts['frames']} frames; {counts['train_scenes']} train / {counts['val_scenes']} val scenes), {args['image_size']} px
  views, {counts['questions']} questions; prepared: {summaries['train']['num_frames']} train /
  {summaries['val']['num_frames']} val frames.
- Configs: `configs/pretrain/tiny_vlm.yaml`{phase2_config} (model `configs/pretrain/tiny_vlm_model.json`),
  `configs/pretrain/tiny_vqvae.yaml`; one thread each (OMP_NUM_THREADS=1), on a shared 2-core CPU.
{phase1_line}{phase2_line}{vq_line}{stream_line}
- Stored: weights {dtype}; {size / MIB:.1f} MiB in all.

{check + chr(10) if check else ""}## Learning curves (validation on the first val batches; the full logs are `{VLM_METRICS_FILE}` and `{VQVAE_DIR}/{METRICS_FILE}`)

VLM{" phase 1" if phase2 is not None else ""} (val loss = text cross-entropy over val items, mostly QA and descriptions; the
meta-action columns score the generated chains of thought among them, one or two rows: a wiring check,
not a measure):

{_table(vlm_curve)}
{phase2_curve}VQ-VAE (val mIoU / IoU in % of the reconstruction inside the camera mask):

{_table(vq_curve)}
{"## Choices and the measurements behind them" + chr(10) + chr(10) + notes if notes else ""}"""


def build_base(root: Path, out: Path, command: str, dtype: str = "float32", seed: int | None = None,
               notes: Path | None = None, check: CheckSlice = HELD_OUT) -> Path:
    """`seed`, when given, must be the world's (a check that ROOT holds the world the command made);
    `notes`: a markdown file quoted in the card (e.g. configs/pretrain/README.md); `check`: the held-out
    slice the folder is measured on (check_slice.json and the card's section)."""
    root, out = Path(root), Path(out)
    world_meta = json.loads((root / "world" / "synth_meta.json").read_text())
    world_seed = world_meta["seed"]
    # the slice is of the base's own world version (a world written before versions existed is 1)
    check = replace(check, world_version=world_meta["args"].get("world_version", 1))
    if seed is not None and seed != world_seed:
        raise ValueError(f"{root / 'world'}: synthesised with seed {world_seed}, not --seed {seed}")
    if check.seed == world_seed:
        raise ValueError(f"the check slice's seed {check.seed} is the training world's: it would not be held out")
    notes_text = _demote_headings(Path(notes).read_text()) if notes is not None else ""
    phase2 = root / PHASE2_RUN
    vlm_ckpt = resolve_checkpoint(phase2 if _has_checkpoints(phase2) else root / PHASE1_RUN)
    vq_ckpt = resolve_checkpoint(root / "vqvae")
    if out.exists():
        check_replaceable(out, COMMAND, {"--root": root})
    # export_backbone creates the folder (it refuses an existing one).
    with dir_swapped_in(out, tmp=hidden_temp(out, "partial", pid=False), old=hidden_temp(out, "old", pid=False),
                        create=False) as tmp:
        export_backbone(vlm_ckpt, tmp, DTYPES[dtype])
        vq_run = tmp / VQVAE_DIR
        copy_vqvae(vq_ckpt, vq_run)
        shutil.copyfile(root / "vqvae" / METRICS_FILE, vq_run / METRICS_FILE)
        (tmp / VLM_METRICS_FILE).write_text("".join(json.dumps(r) + "\n" for r in phase1_records(root)))
        if _has_checkpoints(phase2):
            shutil.copyfile(phase2 / METRICS_FILE, tmp / VLM_ACTIONS_METRICS_FILE)
        if _has_checkpoints(root / STREAM_RUN):  # the pretrained occupancy stream, where ROOT trained one
            copy_occupancy_stream(resolve_checkpoint(root / STREAM_RUN), tmp / STREAM_DIR)
            shutil.copyfile(root / STREAM_RUN / METRICS_FILE, tmp / STREAM_DIR / METRICS_FILE)
        write_marker(tmp, COMMAND)
        numbers = measure(tmp, check)
        write_numbers(tmp / CHECK_FILE, numbers)
        check_text = card_section(numbers, Path(portable_path(out)))
        for _ in range(2):  # the second time with the card's own bytes in the size it states
            text = write_card(root, tmp, out, command, vlm_ckpt, vq_ckpt, dtype, notes_text, check_text)
            (tmp / CARD_FILE).write_text(text)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occvla.experiments.base_card", description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="the pretraining root (world/, prepared/, vlm/, vqvae/)")
    parser.add_argument("--out", type=Path, required=True, help="the base folder to (re)build")
    parser.add_argument("--command", default="benchmarks/pretrain_base.sh", help="the command, for the card")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    parser.add_argument("--seed", type=int, default=None, help="the world's seed, checked against ROOT/world")
    parser.add_argument("--notes", type=Path, default=None, help="a markdown file quoted in the card")
    args = parser.parse_args(argv)
    try:
        path = build_base(args.root, args.out, args.command, args.dtype, args.seed, args.notes)
    except (ValueError, FileNotFoundError, CheckpointError) as exc:
        print(f"base_card: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path} ({_folder_bytes(path) / MIB:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
