"""The annotated-chain formats (occvla/data/annotated_cot.py): the annotations JSONL (round trip, bad
records named by file and line, last record wins, a torn last line ignored but not a torn middle one),
the per-frame review decisions (atomic replace, revisions, a stale save refused, unsafe tokens
refused) and the rule that picks the chain training reads."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from occvla.data.annotated_cot import (
    AnnotationRecord,
    StaleDecisionError,
    choose_chains,
    decisions_dir,
    read_annotations,
    read_decision,
    read_decisions,
    save_decision,
)
from occvla.data.errors import DataFormatError

CHAIN = ("Scene: a car 12 m ahead in the ego lane.\nHistory: the ego vehicle kept speed and went straight.\n"
         "Reasoning: the ego lane is clear, so the ego vehicle will maintain speed and go straight.\n"
         "Meta action: maintain speed, go straight.")


def record(token: str = "tok0", **changes) -> AnnotationRecord:
    base = AnnotationRecord(sample_token=token, scene_name="scene-0001", split="train", model="gpt-4o",
                            prompt_version="v1", image_size=512, description="A car 12 m ahead.", chain=CHAIN,
                            meta_action="maintain speed, go straight", past_meta_action="maintain speed, go straight",
                            flags=(), llm_direction="GO_STRAIGHT", prompt_tokens=1900, completion_tokens=130,
                            cache_keys=("ab" * 32, "cd" * 32))
    return replace(base, **changes)


def write_lines(path, lines: list[str], final_newline: bool = True) -> None:
    path.write_text("\n".join(lines) + ("\n" if final_newline else ""), encoding="utf-8")


# --- the annotations file ---

def test_a_record_round_trips_through_its_json_line(tmp_path):
    flagged = record("tok1", flags=("meta action: the chain says turn left",), llm_direction=None)
    path = tmp_path / "a.jsonl"
    write_lines(path, [record().to_json(), flagged.to_json()])
    assert read_annotations(path) == {"tok0": record(), "tok1": flagged}
    assert read_annotations(path)["tok1"].flagged and not read_annotations(path)["tok0"].flagged


@pytest.mark.parametrize(("change", "message"), [
    (lambda o: o.pop("chain"), "missing field(s) chain"),
    (lambda o: o.update(surprise=1), "unknown field(s) surprise"),
    (lambda o: o.update(image_size=-1), "field image_size must be a non-negative int"),
    (lambda o: o.update(flags="x"), "field flags must be a list of strings"),
    (lambda o: o.update(chain=3), "field chain must be a string"),
    (lambda o: o.update(format_version=2), "format_version 2"),
    (lambda o: o.update(sample_token="../x"), "sample_token: '../x' is not a safe name"),
])
def test_a_bad_record_is_an_error_naming_the_file_and_line(tmp_path, change, message):
    bad = json.loads(record("tok1").to_json())
    change(bad)
    path = tmp_path / "a.jsonl"
    write_lines(path, [record().to_json(), json.dumps(bad), record("tok2").to_json()])
    with pytest.raises(DataFormatError) as err:
        read_annotations(path)
    assert str(err.value).startswith(f"{path}:2: ") and message in str(err.value)


def test_a_missing_or_non_utf8_file_is_named(tmp_path):
    with pytest.raises(DataFormatError, match="no annotations file"):
        read_annotations(tmp_path / "none.jsonl")
    path = tmp_path / "latin1.jsonl"
    path.write_bytes(record().to_json().encode() + b"\n\xe9t\xe9\n")
    with pytest.raises(DataFormatError) as err:
        read_annotations(path)
    assert str(err.value).startswith(f"{path}:2: not UTF-8")
    path.write_bytes(record().to_json().encode() + b"\n" + record("tok1").to_json().encode()[:-3] + b"\xc3")
    assert list(read_annotations(path)) == ["tok0"]  # torn inside a character: still a torn last line


def test_the_last_record_of_a_frame_wins(tmp_path):
    path = tmp_path / "a.jsonl"
    rerun = record(prompt_version="v2", chain=CHAIN.replace("12 m", "11 m"))
    write_lines(path, [record().to_json(), record("tok1").to_json(), "", rerun.to_json()])
    assert read_annotations(path) == {"tok0": rerun, "tok1": record("tok1")}


def test_a_torn_last_line_is_ignored_but_a_torn_middle_line_is_refused(tmp_path):
    whole, torn = record().to_json(), record("tok1").to_json()[:57]
    path = tmp_path / "a.jsonl"
    write_lines(path, [whole, torn], final_newline=False)  # the writer died mid-line
    assert read_annotations(path) == {"tok0": record()}
    write_lines(path, [whole, torn, record("tok2").to_json()])
    with pytest.raises(DataFormatError, match=rf"^{path}:2: not JSON"):
        read_annotations(path)
    # a torn line followed by its newline was not the writer dying mid-line either
    write_lines(path, [whole, torn])
    with pytest.raises(DataFormatError, match=rf"^{path}:2: not JSON"):
        read_annotations(path)


# --- review decisions ---

def test_decisions_live_beside_the_annotations():
    from pathlib import Path

    assert decisions_dir(Path("/x/cot/train.jsonl")) == Path("/x/cot/train.jsonl.review")


def test_save_decision_counts_revisions_and_reads_back(tmp_path):
    folder = tmp_path / "a.jsonl.review"
    assert read_decision(folder, "tok0") is None and read_decisions(folder) == {}
    first = save_decision(folder, "tok0", "accepted", CHAIN, based_on_revision=0)
    assert first.revision == 1 and read_decision(folder, "tok0") == first
    second = save_decision(folder, "tok0", "edited", CHAIN + " ", based_on_revision=1, note="fixed")
    assert second.revision == 2 and read_decision(folder, "tok0") == second
    third = save_decision(folder, "tok0", "rejected", "ignored text", based_on_revision=2)
    assert (third.revision, third.chain) == (3, "")  # a rejection trains on nothing
    assert read_decisions(folder) == {"tok0": third}


def test_save_decision_replaces_the_file_whole(tmp_path):
    """Atomic: the new decision is a new file renamed over the old one, so a reader that opened the old
    file reads it whole, and no temporary file is left."""
    folder = tmp_path / "a.jsonl.review"
    save_decision(folder, "tok0", "accepted", CHAIN, based_on_revision=0)
    path = folder / "tok0.json"
    with path.open(encoding="utf-8") as old:
        save_decision(folder, "tok0", "edited", "x" * 10_000, based_on_revision=1)
        assert json.loads(old.read())["revision"] == 1
    assert json.loads(path.read_text())["revision"] == 2
    assert sorted(p.name for p in folder.iterdir()) == [".lock", "tok0.json"]


def test_a_stale_save_is_refused_and_leaves_the_file_as_it_was(tmp_path):
    folder = tmp_path / "a.jsonl.review"
    save_decision(folder, "tok0", "accepted", CHAIN, based_on_revision=0)
    save_decision(folder, "tok0", "edited", "tab one's edit", based_on_revision=1)
    before = (folder / "tok0.json").read_bytes()
    with pytest.raises(StaleDecisionError) as err:
        save_decision(folder, "tok0", "edited", "tab two's edit", based_on_revision=1)
    assert (err.value.based_on, err.value.current) == (1, 2) and "revision 2 has been saved since" in str(err.value)
    assert (folder / "tok0.json").read_bytes() == before
    with pytest.raises(StaleDecisionError):  # a first save when there already is one
        save_decision(folder, "tok0", "accepted", CHAIN, based_on_revision=0)
    assert (folder / "tok0.json").read_bytes() == before


def test_a_token_that_escapes_the_folder_is_refused(tmp_path):
    folder = tmp_path / "review"
    for token in ("../escaped", "/abs", ".hidden", "a/b", ""):
        with pytest.raises(DataFormatError, match="not a safe name"):
            save_decision(folder, token, "accepted", CHAIN, based_on_revision=0)
        with pytest.raises(DataFormatError, match="not a safe name"):
            read_decision(folder, token)
    assert not (tmp_path / "escaped.json").exists() and sorted(p.name for p in folder.iterdir()) == [".lock"]
    with pytest.raises(ValueError, match="decision must be one of"):
        save_decision(folder, "tok0", "maybe", CHAIN, based_on_revision=0)


def test_a_decision_file_under_another_token_or_malformed_is_named(tmp_path):
    folder = tmp_path / "review"
    saved = save_decision(folder, "tok0", "accepted", CHAIN, based_on_revision=0)
    (folder / "tok1.json").write_text((folder / "tok0.json").read_text())
    with pytest.raises(DataFormatError, match=r"tok1\.json: holds sample_token 'tok0'"):
        read_decisions(folder)
    (folder / "tok1.json").write_text(json.dumps({"sample_token": "tok1", "decision": "ok", "chain": "",
                                                  "revision": 1}))
    with pytest.raises(DataFormatError, match=r"tok1\.json: decision 'ok' is not one of"):
        read_decisions(folder)
    (folder / "tok1.json").unlink()
    assert read_decisions(folder) == {"tok0": saved}


# --- which chain training reads ---

def test_choose_chains_follows_the_flags_and_the_decisions(tmp_path):
    flags = ("not in the annotations: the chain names a bus",)
    records = {t: r for t, r in (
        ("clean", record("clean")),
        ("flagged", record("flagged", flags=flags)),
        ("flagged_accepted", record("flagged_accepted", flags=flags)),
        ("flagged_edited", record("flagged_edited", flags=flags)),
        ("clean_rejected", record("clean_rejected")),
    )}
    folder = tmp_path / "review"
    save_decision(folder, "flagged_accepted", "accepted", "", based_on_revision=0)
    save_decision(folder, "flagged_edited", "edited", "the person's chain", based_on_revision=0)
    save_decision(folder, "clean_rejected", "rejected", "", based_on_revision=0)
    save_decision(folder, "not_annotated", "accepted", "", based_on_revision=0)  # ignored: no record
    chosen, excluded = choose_chains(records, read_decisions(folder))
    assert {t: (c.chain, c.source) for t, c in chosen.items()} == {
        "clean": (CHAIN, "llm"),
        "flagged_accepted": (CHAIN, "reviewed-accepted"),  # the LLM's chain, not the decision's text
        "flagged_edited": ("the person's chain", "reviewed-edited"),
    }
    assert excluded == {"flagged": f"flagged ({flags[0]}), not reviewed", "clean_rejected": "rejected in review"}
