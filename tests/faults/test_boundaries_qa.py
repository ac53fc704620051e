"""NuScenes-QA records: a malformed one stops prepare naming the file, the record and the field, or with
`--skip-bad` is left out and listed in summary.json with that reason, like a bad frame. Then any JSON
value in any field: a question or a DataFormatError. (Numeric answers, string hops and questions of
samples outside the version: tests/data/test_nuscenes_qa.py, tests/data/test_prepare_bad_input.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occvla.cli import main
from occvla.core.nuscenes_qa_vocabulary import QAPair
from occvla.data.errors import DataFormatError
from occvla.data.nuscenes_qa import parse_qa_record, read_qa_file

from .boundaries_world import copy_world

QA_FILE = "nuscenes_qa/NuScenes_train_questions.json"


def _plant(world: Path, index: int, **changes) -> dict:
    path = world / QA_FILE
    content = json.loads(path.read_text())
    record = content["questions"][index]
    for key, value in changes.items():
        if value is None:
            del record[key]
        else:
            record[key] = value
    path.write_text(json.dumps(content))
    return content


@pytest.mark.parametrize(("changes", "message"), [
    ({"question": None}, "field 'question' must be a non-empty string, got None"),
    ({"template_type": "riddle"}, "field 'template_type' 'riddle' is not one of"),
    ({"num_hop": [1]}, "field 'num_hop' must be an integer >= 0, got [1]"),
])
def test_a_malformed_question_stops_prepare_or_is_skipped_and_listed(tmp_path, capsys, changes, message):
    world = copy_world(tmp_path)
    content = _plant(world, 3, **changes)
    token = content["questions"][3]["sample_token"]
    where = f"{world / QA_FILE}: questions[3] (sample_token {token!r})"
    args = ["prepare", "--synthetic", str(world), "--split", "train"]
    assert main([*args, "--out", str(tmp_path / "strict")]) == 2
    assert f"{where} {message}" in capsys.readouterr().err
    assert not (tmp_path / "strict").exists()

    assert main([*args, "--out", str(tmp_path / "lenient"), "--skip-bad"]) == 0
    summary = json.loads((tmp_path / "lenient" / "summary.json").read_text())
    [skipped] = summary["skipped"]
    assert skipped["key"] == "qa:NuScenes_train_questions.json:questions[3]"
    assert skipped["reason"].startswith(f"{where} {message}")
    # Every other question is kept: in a frame, or counted as outside the prepared frames.
    assert summary["num_qa"] + summary["qa_dropped_outside_prepared_frames"] == len(content["questions"]) - 1


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**20), 10**20) | st.floats() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)
_GOOD = {"split": "train", "sample_token": "abc123", "question": "Is there a car?", "answer": "yes", "num_hop": 0,
         "template_type": "exist"}


@settings(derandomize=True, database=None, max_examples=300, deadline=None)
@given(field=st.sampled_from(sorted(_GOOD)), value=_JSON, drop=st.booleans())
def test_any_json_value_in_any_question_field_gives_a_question_or_a_data_format_error(field, value, drop):
    record = dict(_GOOD)
    if drop:
        del record[field]
    else:
        record[field] = value
    try:
        pair, _ = parse_qa_record(record, 0, Path("q.json"))
    except DataFormatError as exc:
        assert str(exc).startswith("q.json: questions[0]")
        return
    assert isinstance(pair, QAPair) and all(isinstance(getattr(pair, f), str) and getattr(pair, f)
                                            for f in ("sample_token", "question", "answer", "template_type"))
    assert isinstance(pair.num_hop, int) and pair.num_hop >= 0


@settings(derandomize=True, database=None, max_examples=150, deadline=None)
@given(content=_JSON | st.fixed_dictionaries({"questions": st.lists(_JSON, max_size=3)}), skip_bad=st.booleans())
def test_any_json_question_file_gives_questions_or_a_data_format_error(tmp_path_factory, content, skip_bad):
    path = tmp_path_factory.getbasetemp() / "NuScenes_train_questions.json"
    path.write_text(json.dumps(content))
    try:
        out = read_qa_file(path, {"abc123"}, skip_bad=skip_bad)
    except DataFormatError as exc:
        assert str(exc).startswith(str(path))
        return
    assert skip_bad or not out.skipped
    assert all(isinstance(p, QAPair) for pairs in out.by_sample.values() for p in pairs)
