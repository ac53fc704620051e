"""OmniDrive-nuScenes as stage-1 data: the synthetic world writes OmniDrive's layout
(<kind>/<split>/<sample_token>.json), `prepare --omnidrive` turns it into the omni_desc / omni_vqa /
omni_conv text tasks (counted in summary.json), malformed files are named or skipped, and a stage-1
run trains on those tasks alone."""

from __future__ import annotations

import functools
import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from occvla.cli import main
from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import TextTask
from occvla.data.errors import DataFormatError
from occvla.data.omnidrive import DESCRIPTION_PROMPTS, KINDS, parse_file
from occvla.data.prepare import PrepareConfig, PrepareSources, prepare_split
from occvla.data.records import TextPair, read_index, read_record
from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.models.stage import Stage
from occvla.train.distributed import DistInfo
from occvla.train.loop import train
from occvla.train.occvla_task import build_occvla_task
from occvla.train.stages import build_task, named_config, resolve_config

OMNI_TASKS = (TextTask.OMNI_DESC, TextTask.OMNI_VQA, TextTask.OMNI_CONV)
CPU = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
FAST = PrepareConfig(verify_images=False)


@pytest.fixture(scope="module")
def omni(tmp_path_factory) -> dict[str, Path]:
    """A 2-scene world (one train, one val scene) prepared with --omnidrive through the CLI."""
    root = tmp_path_factory.mktemp("omni")
    world, prepared = root / "world", root / "prepared"
    assert main(["synth", "--out", str(world), "--scenes", "2", "--frames-per-scene", "9", "--image-size", "112",
                 "--seed", "0", "--workers", "1", "--no-progress"]) == 0
    for split in ("train", "val"):
        extra = ["--tokenizer-from", str(prepared / "train" / TOKENIZER_DIRNAME)] if split == "val" else []
        assert main(["prepare", "--synthetic", str(world), "--omnidrive", str(world / "omnidrive"), "--split", split,
                     "--out", str(prepared / split), "--no-verify-images", *extra]) == 0
    return {"world": world, "omnidrive": world / "omnidrive", "prepared": prepared}


def _files(folder: Path) -> dict[str, object]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}


def test_the_world_writes_omnidrive_files_for_every_key_frame_of_each_split(omni):
    for split in ("train", "val"):
        tokens = {e.sample_token for e in read_index(omni["prepared"] / split).entries}
        for kind in KINDS:
            assert set(_files(omni["omnidrive"] / kind / split)) == tokens, (kind, split)
    desc = next(iter(_files(omni["omnidrive"] / "desc" / "train").values()))
    assert set(desc) == {"description", "action"}  # data_gen/desc.py's fields


def test_prepare_omnidrive_adds_the_three_tasks_and_counts_them_in_the_summary(omni):
    split = omni["prepared"] / "train"
    summary = json.loads((split / "summary.json").read_text())["omnidrive"]
    files = {kind: _files(omni["omnidrive"] / kind / "train") for kind in KINDS}
    expected = {"omni_desc": len(files["desc"]), "omni_vqa": sum(map(len, files["vqa"].values())),
                "omni_conv": sum(map(len, files["conv"].values()))}
    assert summary["items"] == expected and min(expected.values()) > 0
    assert summary["desc_files_read"] == len(files["desc"]) and summary["samples_dropped_outside_prepared_frames"] == 0
    dataset = DrivingDataset(split, DatasetConfig.tiny(tasks=OMNI_TASKS), load_tokenizer(split / TOKENIZER_DIRNAME))
    by_task = {t.value: sum(item.task is t for item in dataset.items) for t in OMNI_TASKS}
    assert by_task == expected


def test_each_conversation_turn_and_vqa_pair_becomes_one_prompt_target_pair(omni):
    split = omni["prepared"] / "train"
    token = read_index(split).entries[0].sample_token
    record = read_record(split, token)
    conv = json.loads((omni["omnidrive"] / "conv" / "train" / f"{token}.json").read_text())
    vqa = json.loads((omni["omnidrive"] / "vqa" / "train" / f"{token}.json").read_text())
    desc = json.loads((omni["omnidrive"] / "desc" / "train" / f"{token}.json").read_text())
    assert record.omnidrive.conv == tuple(TextPair(t["question"], t["answer"]) for t in conv)
    assert record.omnidrive.vqa == tuple(TextPair(t["question"], t["answer"]) for t in vqa)
    (description,) = record.omnidrive.description
    assert description.target == desc["description"] and description.prompt in DESCRIPTION_PROMPTS
    # The dataset serves them in order, each with its own target (not the other turns).
    dataset = DrivingDataset(split, DatasetConfig.tiny(tasks=(TextTask.OMNI_CONV,)),
                             load_tokenizer(split / TOKENIZER_DIRNAME))
    served = [dataset[i] for i, item in enumerate(dataset.items) if item.frame == 0]
    assert [(s.prompt_text, s.target_text) for s in served] == [(t["question"], t["answer"]) for t in conv]


def test_parse_file_names_the_entry_and_field_of_a_malformed_file():
    path = Path("vqa/train/tok.json")
    with pytest.raises(DataFormatError, match=r"vqa/train/tok.json: \[1\] field 'answer'"):
        parse_file("vqa", [{"question": "q", "answer": "a"}, {"question": "q", "answer": 3}], path, "tok")
    with pytest.raises(DataFormatError, match="field 'description'"):
        parse_file("desc", {"action": "go"}, Path("desc/train/tok.json"), "tok")
    with pytest.raises(DataFormatError, match="must be a list"):
        parse_file("conv", {"question": "q", "answer": "a"}, Path("conv/train/tok.json"), "tok")


def _sources_with(world: Path, omnidrive: Path) -> PrepareSources:
    return replace(PrepareSources.synthetic(world), omnidrive_root=omnidrive)


def test_a_malformed_file_is_named_or_skipped_and_counted_with_skip_bad(omni, tmp_path):
    folder = Path(shutil.copytree(omni["omnidrive"], tmp_path / "omnidrive"))
    bad = sorted((folder / "conv" / "train").glob("*.json"))[0]
    turns = json.loads(bad.read_text())
    turns[1]["answer"] = None
    bad.write_text(json.dumps(turns))
    sources = _sources_with(omni["world"], folder)
    with pytest.raises(DataFormatError, match=rf"{bad.name}: \[1\] field 'answer'"):
        prepare_split(sources, "train", tmp_path / "refused", FAST)
    assert not (tmp_path / "refused").exists()
    summary = prepare_split(sources, "train", tmp_path / "skipped", PrepareConfig(verify_images=False, skip_bad=True))
    (entry,) = [s for s in summary["skipped"] if s["key"].startswith("omnidrive:")]
    assert entry["key"] == f"omnidrive:conv/train/{bad.name}" and "[1] field 'answer'" in entry["reason"]
    full = json.loads((omni["prepared"] / "train" / "summary.json").read_text())["omnidrive"]["items"]
    assert summary["omnidrive"]["items"] == {**full, "omni_conv": full["omni_conv"] - len(turns)}
    assert summary["omnidrive"]["frames_with"]["omni_conv"] == summary["num_frames"] - 1


def test_an_unsafe_file_name_a_broken_file_or_a_missing_folder_is_refused_by_name(omni, tmp_path):
    folder = Path(shutil.copytree(omni["omnidrive"], tmp_path / "omnidrive"))
    (folder / "vqa" / "train" / ".hidden.json").write_text("[]")
    with pytest.raises(DataFormatError, match=r"\.hidden\.json: file name \(the sample token\)"):
        prepare_split(_sources_with(omni["world"], folder), "train", tmp_path / "a", FAST)
    (folder / "vqa" / "train" / ".hidden.json").unlink()
    broken = sorted((folder / "desc" / "train").glob("*.json"))[0]
    broken.write_text('{"description": ')
    with pytest.raises(DataFormatError, match=rf"{broken.name}: OmniDrive file is not valid JSON"):
        prepare_split(_sources_with(omni["world"], folder), "train", tmp_path / "a", FAST)
    shutil.rmtree(folder / "desc" / "train")
    with pytest.raises(DataFormatError, match=r"desc/train: OmniDrive folder is missing"):
        prepare_split(_sources_with(omni["world"], folder), "train", tmp_path / "b", FAST)


def test_the_paper_preset_stage_1_trains_on_omnidrive_and_a_split_without_it_is_refused(omni, tmp_path):
    assert named_config("paligemma2-3b-224", Stage.DRIVING_FINETUNE).text_tasks == tuple(OMNI_TASKS)
    assert named_config("tiny", Stage.DRIVING_FINETUNE).text_tasks == ()  # the tiny / demo mixture stays
    plain = tmp_path / "plain"
    prepare_split(PrepareSources.synthetic(omni["world"]), "train", plain / "train", FAST)
    config = resolve_config("tiny", Stage.DRIVING_FINETUNE,
                            ["text_tasks=[omni_desc,omni_vqa,omni_conv]", "text_task_repeats=[]"])
    with pytest.raises(ValueError, match="prepare the split with --omnidrive"):
        build_occvla_task(config, CPU, plain)


def test_a_stage_1_run_trains_on_the_omnidrive_tasks(omni, tmp_path):
    data = omni["prepared"]
    config = resolve_config("tiny", Stage.DRIVING_FINETUNE, [
        "text_tasks=[omni_desc,omni_vqa,omni_conv]", "text_task_repeats=[]", "max_steps=2", "global_batch_size=2",
        "micro_batch_size=1", "optim.warmup_steps=0", "val_batches=1", "val_every=2", "checkpoint_every=2"])
    task = build_occvla_task(config, CPU, data)
    summary = json.loads((data / "train" / "summary.json").read_text())["omnidrive"]["items"]
    assert {item.task for item in task.train_dataset.items} == set(OMNI_TASKS)
    assert len(task.train_dataset) == sum(summary.values())
    result = train(config, functools.partial(build_task, data=data), tmp_path / "s1", progress=False)
    assert sorted(result.train_losses) == [1, 2] and all(math.isfinite(v) for v in result.train_losses.values())
    assert (tmp_path / "s1" / "tokenizer" / "tokenizer.json").is_file()
