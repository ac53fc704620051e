"""The paper's annotation pipeline end to end on the micro world: `occvla annotate` against the scripted
OpenAI-compatible server on 127.0.0.1 (real HTTP, the real openai client), `occvla prepare --cot-from`
its file, and stage 1 of the tiny OccVLA trained on that split: the CoT texts the run trains on are
the LLM's chains, token for token."""

from __future__ import annotations

import json
import re

from occvla.cli import main
from occvla.data.annotated_cot import read_annotations
from occvla.data.records import read_index, read_record
from occvla.models.stage import Stage
from occvla.train.loop import train
from occvla.train.stages import build_task, resolve_config

from .helpers import annotate
from .llm_server import OracleLLM

STEPS = 2
# The micro train split's 3 labelled frames, one global batch of CoT items.
STAGE1 = [f"max_steps={STEPS}", "global_batch_size=3", "micro_batch_size=1", "optim.warmup_steps=1",
          "val_batches=0", "text_tasks=[cot]", "checkpoint_every=100"]


class RoughDistancesLLM(OracleLLM):
    """The oracle, but every distance it describes is read 1 m long (within the checks' 2 m tolerance),
    as a real model reading distances off the images would: its chains pass every check and are not the
    template's, so the texts the run trains on show where they came from."""

    def reply(self, body: dict, fault: str | None) -> dict:
        out = super().reply(body, fault)
        if any(p.get("type") == "image_url" for p in body["messages"][0]["content"]):
            message = out["choices"][0]["message"]
            message["content"] = re.sub(r"\b(\d+) m\b", lambda m: f"{int(m.group(1)) + 1} m", message["content"])
        return out


def test_annotated_chains_are_what_stage_1_trains_on(micro_world, tmp_path):
    template_split = micro_world["prepared"] / "train"
    annotations = tmp_path / "cot" / "train.jsonl"
    with RoughDistancesLLM(micro_world["truth"]) as llm:
        assert annotate(template_split, llm.url, annotations, "--concurrency", "2") == 0
    records = read_annotations(annotations)
    assert len(records) == 3 and not any(r.flagged for r in records.values())

    split = tmp_path / "data" / "train"
    assert main(["prepare", "--synthetic", str(micro_world["world"]), "--split", "train", "--out", str(split),
                 "--cot-from", str(annotations)]) == 0
    summary = json.loads((split / "summary.json").read_text())
    assert summary["cot_source"] == {"llm": 3} and summary["cot_from"]["frames_in_file"] == 3
    labelled = [e.sample_token for e in read_index(split).entries if e.has_meta_action]
    assert sorted(labelled) == sorted(records)
    for token in labelled:
        assert read_record(split, token).cot.target == records[token].chain
    # the LLM's chains are not the template's (else this would not show where the text came from)
    assert all(read_record(template_split, t).cot.target != records[t].chain for t in labelled)

    tasks = []

    def build_and_keep(config, info):
        tasks.append(build_task(config, info, data=split))
        return tasks[-1]

    config = resolve_config("tiny", Stage.parse("1"), STAGE1)
    result = train(config, build_and_keep, tmp_path / "s1", progress=False)
    assert result.final_step == STEPS and sorted(result.train_losses) == list(range(1, STEPS + 1))
    assert (tmp_path / "s1" / "tokenizer" / "tokenizer.json").is_file()

    # What the run's own training set yields: every item a CoT item (the preset repeats each frame's)
    # whose target is the LLM's chain.
    (task,) = tasks
    dataset = task.train_dataset
    tokens = [dataset.index.entries[item.frame].sample_token for item in dataset.items]
    assert {item.task.value for item in dataset.items} == {"cot"} and set(tokens) == set(records)
    for i, token in enumerate(tokens):
        sample = dataset[i]
        record = read_record(split, token)
        llm_text = dataset.processor.encode_training(record.cot.prompt, records[token].chain)
        assert sample.input_ids == llm_text.input_ids and sample.labels == llm_text.labels
        template = read_record(template_split, token).cot.target
        assert sample.labels != dataset.processor.encode_training(record.cot.prompt, template).labels
