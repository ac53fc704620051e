"""`prepare --cot-from FILE` on the micro synthetic world: each labelled frame's CoT target is the chain
`choose_chains` picks (unflagged, or accepted / edited in review) where it still fits the frame, and
the template elsewhere; summary.json counts each source and why the template was kept, and names the
file; a missing or malformed file is a one-line error naming it."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from occvla.cli import main
from occvla.data.annotated_cot import AnnotationRecord, decisions_dir, save_decision
from occvla.data.cot import UNKNOWN_PAST_TEXT, parse_cot
from occvla.data.cot_source import CHAIN_DOES_NOT_PARSE, CHAIN_OTHER_ACTION, NOT_IN_FILE
from occvla.data.prepare import PrepareSources, prepare_split
from occvla.data.records import read_index, read_record


def llm_chain(template: str, tag: int) -> str:
    """A chain in the CoT layout that differs from the template: the template's first object only, at a
    distance of its own, and a clear lane; the History and Meta action lines kept."""
    scene, history, _, final = template.split("\n")
    first = scene.removeprefix("Scene: ").split("; ")[0].rstrip(".")
    kind, rest = first.split(" ", 1)
    where = rest.split(" ", 2)[2]  # "ahead left (moving)"
    action = final.removeprefix("Meta action: ").rstrip(".")
    velocity, direction = action.split(", ")
    return "\n".join([f"Scene: {kind} {40 + tag} m {where}.", history,
                      f"Reasoning: the ego lane is clear, so the ego vehicle will {velocity} and {direction}.", final])


def other_action(chain: str) -> str:
    return chain.replace("go straight", "turn left")


def annotation(record, chain: str, flags: tuple[str, ...] = ()) -> AnnotationRecord:
    past = UNKNOWN_PAST_TEXT if record.past_meta_action is None else record.past_meta_action.to_text()
    return AnnotationRecord(sample_token=record.sample_token, scene_name=record.scene_name, split="train",
                            model="test-vlm", prompt_version="v1", image_size=512, description="A road.",
                            chain=chain, meta_action=record.meta_action.to_text(), past_meta_action=past,
                            flags=flags)


@pytest.fixture(scope="module")
def annotated(micro_splits, tmp_path_factory):
    """An annotations file over the micro train split, one frame per rule, and its review decisions;
    returns (file, {token: the target expected}, {token: why the template is expected})."""
    split = micro_splits["train"]
    frames = [read_record(split, e.sample_token) for e in read_index(split).entries if e.has_meta_action]
    assert len(frames) >= 9 and all("go straight" in f.cot.target for f in frames[:8])
    path = tmp_path_factory.mktemp("cot") / "train.jsonl"
    flag = ("not in the annotations: the chain names a bus",)
    chains = [llm_chain(f.cot.target, i) for i, f in enumerate(frames)]
    lines = [
        annotation(frames[0], chains[0]),  # unflagged: chosen
        annotation(frames[1], "an older chain"),  # replaced by the next line for the same frame
        annotation(frames[1], chains[1]),
        annotation(frames[2], chains[2], flag),  # flagged, not reviewed: template
        annotation(frames[3], chains[3], flag),  # flagged, edited in review: the person's chain
        annotation(frames[4], chains[4], flag),  # flagged, accepted in review: the LLM's chain
        annotation(frames[5], chains[5]),  # unflagged, rejected in review: template
        annotation(frames[6], other_action(chains[6])),  # ends in another action than the label: template
        annotation(frames[7], chains[7].replace("Reasoning: ", "Thinking: ")),  # does not parse: template
    ]
    elsewhere = AnnotationRecord(sample_token="notinthissplit0", scene_name="scene-9999", split="train",
                                 model="other-vlm", prompt_version="v0", image_size=512, description="",
                                 chain=chains[0], meta_action="keep speed, go straight",
                                 past_meta_action=UNKNOWN_PAST_TEXT)
    path.write_text("".join(r.to_json() + "\n" for r in [*lines, elsewhere]))
    edited = llm_chain(frames[3].cot.target, 99)
    review = decisions_dir(path)
    save_decision(review, frames[3].sample_token, "edited", edited, based_on_revision=0)
    save_decision(review, frames[4].sample_token, "accepted", "", based_on_revision=0)
    save_decision(review, frames[5].sample_token, "rejected", "", based_on_revision=0)
    expected = {f.sample_token: f.cot.target for f in frames}  # the template unless said otherwise
    expected.update({frames[0].sample_token: chains[0], frames[1].sample_token: chains[1],
                     frames[3].sample_token: edited, frames[4].sample_token: chains[4]})
    because = {f.sample_token: NOT_IN_FILE for f in frames[8:]}
    because.update({frames[2].sample_token: "flagged, not reviewed", frames[5].sample_token: "rejected in review",
                    frames[6].sample_token: CHAIN_OTHER_ACTION, frames[7].sample_token: CHAIN_DOES_NOT_PARSE})
    return path, expected, because


def _check_split(out: Path, annotations: Path, expected: dict[str, str], because: dict[str, str]) -> None:
    targets = {e.sample_token: read_record(out, e.sample_token).cot.target
               for e in read_index(out).entries if e.has_meta_action}
    assert targets == expected
    for target in targets.values():
        parse_cot(target)  # every target, chosen or template, is in the trained layout
    summary = json.loads((out / "summary.json").read_text())
    kept = len(because)
    assert summary["cot_source"] == {"llm": 2, "reviewed-accepted": 1, "reviewed-edited": 1, "template": kept}
    reasons: dict[str, int] = {}
    for why in because.values():
        reasons[why] = reasons.get(why, 0) + 1
    assert summary["cot_from"] == {
        "annotations": str(annotations.resolve()), "decisions": str(decisions_dir(annotations).resolve()),
        "prompt_versions": ["v0", "v1"], "models": ["other-vlm", "test-vlm"],
        "frames_in_file": 9, "frames_reviewed": 3, "frames_in_file_not_in_split": 1,
        "template_because": dict(sorted(reasons.items())),
    }


def test_each_target_is_the_chosen_chain_or_the_template_and_the_summary_counts_them(micro_world, annotated,
                                                                                     tmp_path):
    path, expected, because = annotated
    sources = PrepareSources.synthetic(micro_world)
    out = tmp_path / "train"
    prepare_split(replace(sources, cot_from=path), "train", out)
    _check_split(out, path, expected, because)
    # without --cot-from the same split is the template everywhere, and says so
    plain = tmp_path / "plain"
    summary = prepare_split(sources, "train", plain)
    assert summary["cot_from"] is None and summary["cot_source"] == {"template": len(expected)}


def test_the_cli_reads_the_annotations_too(micro_world, annotated, tmp_path, capsys):
    path, expected, because = annotated
    out = tmp_path / "train"
    assert main(["prepare", "--synthetic", str(micro_world), "--split", "train", "--out", str(out),
                 "--cot-from", str(path)]) == 0
    _check_split(out, path, expected, because)
    assert '"reviewed-edited": 1' in capsys.readouterr().out


@pytest.mark.parametrize("kind", ["missing", "malformed", "bad decision"])
def test_a_missing_or_malformed_file_is_a_one_line_error_naming_it(micro_world, annotated, tmp_path, capsys, kind):
    good, _, _ = annotated
    path = tmp_path / "cot.jsonl"
    if kind == "malformed":
        lines = good.read_text().splitlines()
        path.write_text("\n".join([lines[0], lines[1][:40], *lines[2:]]) + "\n")
        named = f"{path}:2: not JSON"
    elif kind == "bad decision":
        path.write_text(good.read_text())
        token = json.loads(good.read_text().splitlines()[0])["sample_token"]
        decisions_dir(path).mkdir()
        (decisions_dir(path) / f"{token}.json").write_text('{"sample_token": "' + token + '", "decision": "maybe"}')
        named = f"{decisions_dir(path) / token}.json: unknown field(s) [], missing field(s) ['chain', 'revision']"
    else:
        named = f"{path}: no annotations file"
    out = tmp_path / "train"
    assert main(["prepare", "--synthetic", str(micro_world), "--split", "train", "--out", str(out),
                 "--cot-from", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"occvla prepare: error: {named}"), err
    assert not out.exists()
