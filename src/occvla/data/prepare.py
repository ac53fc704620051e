"""`prepare`: a nuScenes dataroot + Occ3D gts + NuScenes-QA questions (real or synthetic) -> a
prepared split (layout in records.py).

Every key frame of every scene becomes a record, as the published Occ3D and NuScenes-QA numbers are
on every key frame (Occ3D-nuScenes val: 6,019 frames). A scene's first key frames get their missing
history padded and flagged (`history_valid`); its last ones a partial future (`future_valid`), and
those with fewer than `min_future_steps` future key frames no meta-action label. The summary counts
the frames of each evaluation set (`frame_sets`, see `_summary`). Bad input raises a
DataFormatError naming the file/record/field, or with `skip_bad` is skipped and listed in the
summary with its reason. The split is written to a temporary directory beside the output and
renamed into place only when complete, so a failed or interrupted run leaves nothing that looks
like a split.
"""

from __future__ import annotations

import errno
import multiprocessing
import re
import shutil
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from occvla.atomic_write import dir_swapped_in, hidden_temp
from occvla.data.cot import UNKNOWN_PAST_TEXT
from occvla.data.cot_source import AnnotatedChains
from occvla.data.errors import DataFormatError, OutOfSpaceError
from occvla.data.occ3d import ANNOTATIONS_FILENAME, SPLIT_KEYS, load_scene_split
from occvla.data.prepare_config import SPLITS, PrepareConfig, PrepareSources
from occvla.data.prepare_scene import ScenePreparer, SceneResult, Written
from occvla.data.records import (
    FRAMES_DIRNAME,
    SPLIT_FORMAT_VERSION,
    SUMMARY_FILENAME,
    IndexEntry,
    SplitIndex,
    write_index,
    write_json,
)
from occvla.data.tokenizer import TOKENIZER_DIRNAME, build_tiny_tokenizer, load_tokenizer
from occvla.output_dir import check_replaceable, output_lock, remove_stale_temps, write_marker

__all__ = ["SPLITS", "PrepareConfig", "PrepareSources", "prepare_split"]

BYTES_PER_MIB = 1 << 20
COMMAND = "prepare"  # the name in the output folder's marker and lock (occvla/output_dir.py)


def _summary(split: str, sources: PrepareSources, config: PrepareConfig, records: list[Written], skipped: list[dict],
             counts: Counter, annotated: AnnotatedChains | None = None) -> dict:
    def dist(values) -> dict:
        return dict(sorted(Counter(values).items()))

    labelled = [r for r in records if r.meta_action is not None]
    return {
        "split": split,
        "nuscenes_version": sources.nuscenes_version,
        "num_scenes": counts["scenes"],
        "num_key_frames": counts["key_frames"],
        "num_frames": len(records),
        "num_qa": sum(len(r.qa_kinds) for r in records),
        "min_future_steps": config.min_future_steps,
        # The frames each metric scores (what `occvla eval` reports beside every number).
        "frame_sets": {
            "qa_and_occupancy": len(records),  # every prepared key frame
            "qa_with_questions": sum(bool(r.qa_kinds) for r in records),
            "planning_l2_collision": sum(r.full_future for r in records),  # all 6 future waypoints
            "meta_action_and_planner_training": len(labelled),  # >= min_future_steps future key frames
        },
        "frames_with_padded_history": sum(r.padded_history for r in records),
        "frames_with_partial_future": sum(not r.full_future for r in records),
        "qa_dropped_outside_prepared_frames": counts["qa_dropped_outside_prepared_frames"],
        # What reading the NuScenes-QA file changed or left out (see nuscenes_qa.py).
        "qa_answers_coerced_to_str": counts["qa_answers_coerced_to_str"],
        "qa_num_hops_coerced_to_int": counts["qa_num_hops_coerced_to_int"],
        "qa_skipped_sample_not_in_version": counts["qa_skipped_sample_not_in_version"],
        "meta_velocity": dist(r.meta_action.velocity.name for r in labelled),
        "meta_direction": dist(r.meta_action.direction.name for r in labelled),
        "meta_action": dist(r.meta_action.to_text() for r in labelled),
        # Where each label's direction came from: the HD map, or the trajectory rule and why (lane_map.py).
        "meta_direction_source": {k.split(":", 1)[1]: v for k, v in sorted(counts.items())
                                  if k.startswith("meta_direction_source:")},
        # Where each prepared frame's velocity / acceleration came from (data/can_bus.py): the CAN bus
        # expansion's pose message at the key frame, or the ego poses' differences, and why.
        "ego_state_source": _prefixed(counts, "ego_state_source:"),
        "ego_state_fallback": _prefixed(counts, "ego_state_fallback:"),
        "past_meta_action": dist(UNKNOWN_PAST_TEXT if r.past_meta_action is None else r.past_meta_action.to_text()
                                 for r in records),
        "qa_template_types": dist(kind for r in records for kind in r.qa_kinds),
        # Where each labelled frame's CoT target came from (template / llm / reviewed-*; cot_source.py).
        "cot_source": _prefixed(counts, "cot_source:"),
        "cot_from": _cot_from_summary(annotated, records, counts),
        "omnidrive": _omnidrive_summary(sources, records, counts),
        "num_skipped": len(skipped),
        "num_skipped_by_reason": dict(sorted(Counter(skip_reason(s) for s in skipped).items())),
        "skipped": skipped,
    }


def _prefixed(counts: Counter, prefix: str) -> dict[str, int]:
    return {k.removeprefix(prefix): v for k, v in sorted(counts.items()) if k.startswith(prefix)}


def _cot_from_summary(annotated: AnnotatedChains | None, records: list[Written], counts: Counter) -> dict | None:
    """The annotations file behind the chains, its prompt versions, and why frames kept the template."""
    if annotated is None:
        return None
    prepared = {r.sample_token for r in records}
    return {**annotated.provenance(),
            "frames_in_file_not_in_split": sum(t not in prepared for t in (*annotated.chosen, *annotated.excluded)),
            "template_because": _prefixed(counts, "cot_template_because:")}


_RECORD_FIELD = re.compile(r"(\w+)\.json record '[^']*' field '([^']+)'")


def skip_reason(entry: dict) -> str:
    """What kind of record a skip was for, as summary.json counts them: a QA record, an OmniDrive file,
    or (a frame) the nuScenes table and field its reason names; 'other' where it names none."""
    key, reason = entry["key"], entry["reason"]
    if key.startswith("qa:"):
        return "qa record"
    if key.startswith("omnidrive:"):
        return "omnidrive file"
    match = _RECORD_FIELD.search(reason)
    return f"{match.group(1)}.{match.group(2)}" if match else "other"


def _omnidrive_summary(sources: PrepareSources, records: list[Written], counts: Counter) -> dict | None:
    """Items of each OmniDrive task (the dataset's omni_desc / omni_vqa / omni_conv), the frames with
    any, and what reading the files left out (occvla/data/omnidrive.py)."""
    if sources.omnidrive_root is None:
        return None
    tasks = ("omni_desc", "omni_vqa", "omni_conv")
    return {
        "root": str(Path(sources.omnidrive_root).resolve()),
        "items": {task: sum(r.omni_counts[k] for r in records) for k, task in enumerate(tasks)},
        "frames_with": {task: sum(r.omni_counts[k] > 0 for r in records) for k, task in enumerate(tasks)},
        # <kind>_files_read, <kind>_files_sample_not_in_version, samples_dropped_outside_prepared_frames
        **{k.removeprefix("omnidrive_"): v for k, v in sorted(counts.items()) if k.startswith("omnidrive_")},
    }


# The preparer a forked worker inherits (set just before the pool forks; never pickled).
_WORKER_PREPARER: ScenePreparer | None = None


def _prepare_in_worker(task: tuple[str, Path]) -> SceneResult:
    name, out_tmp = task
    return _WORKER_PREPARER.prepare_scene(name, out_tmp)


def _prepare_scenes(sources: PrepareSources, split: str, config: PrepareConfig, out_tmp: Path,
                    progress: bool) -> tuple[list[Written], set[str], dict]:
    global _WORKER_PREPARER
    scene_names = load_scene_split(sources.occ3d_root, split)
    repeated = sorted(name for name, n in Counter(scene_names).items() if n > 1)
    if repeated:  # each would be prepared (and counted) twice, its records written over each other
        raise DataFormatError(f"{Path(sources.occ3d_root) / ANNOTATIONS_FILENAME}: field {SPLIT_KEYS[split]!r} lists "
                              f"scene(s) {', '.join(map(repr, repeated))} more than once")
    preparer = ScenePreparer(sources, split, config)
    tasks = [(name, out_tmp) for name in scene_names]
    bar = dict(desc=f"prepare {split}", disable=not progress, unit="scene", total=len(tasks))
    if config.workers == 1:
        results = [preparer.prepare_scene(name, tmp) for name, tmp in tqdm(tasks, **bar)]
    else:
        # fork: workers share the parsed devkit tables instead of each loading them again.
        _WORKER_PREPARER = preparer
        try:
            with multiprocessing.get_context("fork").Pool(config.workers) as pool:
                # imap keeps the scene order, so the output does not depend on the worker count.
                results = list(tqdm(pool.imap(_prepare_in_worker, tasks), **bar))
        finally:
            _WORKER_PREPARER = None
    written = [w for r in results for w in r.written]
    texts = set().union(*(r.texts for r in results))
    # Malformed questions and OmniDrive files first.
    skipped = preparer.qa_file.skipped + preparer.omnidrive.skipped + [s for r in results for s in r.skipped]
    counts = sum((r.counts for r in results), Counter())
    used = set().union(*(r.qa_used for r in results))
    # Questions of skipped frames, and of samples outside this split's scenes.
    counts["qa_dropped_outside_prepared_frames"] = sum(len(v) for t, v in preparer.qa.items() if t not in used)
    counts.update({f"qa_{k}": v for k, v in preparer.qa_file.counts.items()})
    counts.update({f"omnidrive_{k}": v for k, v in preparer.omnidrive.counts.items()})
    counts["omnidrive_samples_dropped_outside_prepared_frames"] = sum(
        t not in used for t in preparer.omnidrive.by_sample)
    return written, texts, _summary(split, sources, config, written, skipped, counts, preparer.annotated)


def prepare_split(
    sources: PrepareSources,
    split: str,
    out_dir: Path,
    config: PrepareConfig | None = None,
    tokenizer_from: Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> dict:
    """Write the prepared split to `out_dir` (atomically, one writer at a time) and return its summary.
    `overwrite` replaces only a split prepare wrote before, never one holding or inside a source."""
    config = config if config is not None else PrepareConfig()
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out_dir, COMMAND):
        remove_stale_temps(out_dir)
        if out_dir.exists() and not overwrite:
            raise FileExistsError(f"{out_dir}: already exists (pass overwrite=True / --overwrite to replace it)")
        if out_dir.exists():
            check_replaceable(out_dir, COMMAND, {
                "the nuScenes dataroot": sources.nuscenes_dataroot, "the Occ3D root": sources.occ3d_root,
                "the NuScenes-QA folder": sources.qa_root, "the lane map": sources.lanes_path,
                "the OmniDrive folder": sources.omnidrive_root, "--cot-from": sources.cot_from,
                "--tokenizer-from": tokenizer_from})
        return _write_split(sources, split, out_dir, config, tokenizer_from, progress)


def _write_split(sources: PrepareSources, split: str, out_dir: Path, config: PrepareConfig,
                 tokenizer_from: Path | None, progress: bool) -> dict:
    tmp = hidden_temp(out_dir, "partial")  # the previous split, if any, waits as .NAME.old-PID until this is in
    written = 0  # bytes in tmp when an OSError struck, measured before it is removed
    try:
        with dir_swapped_in(out_dir, tmp=tmp):
            try:
                (tmp / FRAMES_DIRNAME).mkdir()
                summary = _fill_split(sources, split, config, tokenizer_from, progress, tmp)
            except OSError:
                written = _tree_bytes(tmp)
                raise
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        free = shutil.disk_usage(out_dir.parent).free
        raise OutOfSpaceError(
            exc.errno, f"{out_dir}: no space left on the device while writing {exc.filename or tmp}: the split "
                       f"needs more than the {written / BYTES_PER_MIB:.1f} MiB written before the disk filled, and "
                       f"{free / BYTES_PER_MIB:.1f} MiB are free in {out_dir.parent}; the partial split was "
                       "removed, nothing else changed") from exc
    return summary


def _fill_split(sources: PrepareSources, split: str, config: PrepareConfig, tokenizer_from: Path | None,
                progress: bool, tmp: Path) -> dict:
    records, texts, summary = _prepare_scenes(sources, split, config, tmp, progress)
    if not records:
        raise DataFormatError(f"{sources.nuscenes_dataroot}: split {split!r} produced no frames ({summary['skipped'][:3]})")
    tokenizer = (load_tokenizer(tokenizer_from) if tokenizer_from is not None
                 else build_tiny_tokenizer(sorted(texts), config.tokenizer_vocab_size))
    tokenizer.save_pretrained(str(tmp / TOKENIZER_DIRNAME))
    index = SplitIndex(
        format_version=SPLIT_FORMAT_VERSION,
        split=split,
        nuscenes_version=sources.nuscenes_version,
        nuscenes_dataroot=str(Path(sources.nuscenes_dataroot).resolve()),
        occ3d_root=str(Path(sources.occ3d_root).resolve()),
        entries=tuple(IndexEntry(r.sample_token, r.scene_name, len(r.qa_kinds), r.meta_action is not None,
                                 *r.omni_counts)
                      for r in records),
    )
    write_index(tmp, index)
    write_marker(tmp, COMMAND)
    write_json(tmp / SUMMARY_FILENAME, summary)  # last: marks the split complete
    return summary


def _tree_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) if folder.is_dir() else 0
