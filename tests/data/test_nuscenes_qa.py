"""Reading NuScenes-QA question files as the official loader does: count answers stored as JSON
numbers become strings (str()), hops written as strings become ints (int()), each coercion counted;
questions of samples outside the loaded version are skipped and counted; anything else unreadable is
an error naming the file, the record and the field."""

import json
from pathlib import Path

import pytest

from occvla.core.nuscenes_qa_vocabulary import QAPair
from occvla.data.errors import DataFormatError
from occvla.data.nuscenes_qa import load_qa, read_qa_file


def _record(**overrides) -> dict:
    record = {"split": "train", "sample_token": "s0", "question": "How many cars are there?", "answer": 2,
              "num_hop": 0, "template_type": "count"}
    return {**record, **overrides}


def _write(tmp_path, records) -> Path:
    path = tmp_path / "NuScenes_train_questions.json"
    path.write_text(json.dumps({"info": {"version": "1.0"}, "questions": records}))
    return path


def test_numeric_answers_become_strings_and_string_hops_ints_each_counted(tmp_path):
    path = _write(tmp_path, [
        _record(),  # the official form of a count: a JSON number
        _record(answer="3"),
        _record(template_type="exist", question="Are there any cars?", answer="yes", num_hop="1"),
    ])
    qa = read_qa_file(path, known_samples={"s0"})
    assert qa.by_sample["s0"] == [
        QAPair("s0", "How many cars are there?", "2", 0, "count"),
        QAPair("s0", "How many cars are there?", "3", 0, "count"),
        QAPair("s0", "Are there any cars?", "yes", 1, "exist"),
    ]
    assert dict(qa.counts) == {"answers_coerced_to_str": 1, "num_hops_coerced_to_int": 1,
                               "skipped_sample_not_in_version": 0}
    assert load_qa(path) == qa.by_sample["s0"]


def test_questions_of_samples_outside_the_version_are_skipped_and_counted(tmp_path):
    path = _write(tmp_path, [_record(), _record(sample_token="trainval-only"), _record(sample_token="s1")])
    qa = read_qa_file(path, known_samples={"s0", "s1"})
    assert sorted(qa.by_sample) == ["s0", "s1"]
    assert qa.counts["skipped_sample_not_in_version"] == 1
    assert qa.counts["answers_coerced_to_str"] == 3  # every record is read, skipped or not


@pytest.mark.parametrize(("index", "change", "message"), [
    (1, {"num_hop": "abc"}, r"questions\[1\] \(sample_token 's0'\) field 'num_hop' must be an integer >= 0, got 'abc'"),
    (0, {"num_hop": -1}, r"questions\[0\] \(sample_token 's0'\) field 'num_hop' must be an integer >= 0"),
    (0, {"num_hop": True}, r"field 'num_hop' must be an integer >= 0, got True"),
    (1, {"question": None}, r"questions\[1\] \(sample_token 's0'\) field 'question' must be a non-empty string"),
    (0, {"answer": True}, r"field 'answer' must be a string or a count \(integer >= 0\), got True"),
    (0, {"answer": 2.5}, r"field 'answer' must be a string or a count"),
    (0, {"template_type": "colour"}, r"field 'template_type' 'colour' is not one of"),
    (1, {"sample_token": 7}, r"questions\[1\] field 'sample_token' must be a non-empty string, got 7"),
])
def test_unreadable_record_names_file_record_and_field(tmp_path, index, change, message):
    records = [_record(), _record()]
    for field, value in change.items():
        if value is None:
            del records[index][field]
        else:
            records[index][field] = value
    path = _write(tmp_path, records)
    with pytest.raises(DataFormatError, match=message) as info:
        read_qa_file(path, known_samples={"s0"})
    assert str(info.value).startswith(f"{path}: ")


def test_a_file_without_a_questions_list_is_an_error(tmp_path):
    path = tmp_path / "NuScenes_val_questions.json"
    path.write_text(json.dumps({"info": {}}))
    with pytest.raises(DataFormatError, match="needs a 'questions' list"):
        read_qa_file(path, known_samples=set())
