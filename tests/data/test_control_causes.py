"""The chain of thought names the traffic control the images show (world version 2): the rules that read
a frame's truth into causes, the CoT's text and its parse, the reader's errors, and prepare on a real
version-2 world naming a red light where the simulator had one in view."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from occvla.core.meta_action import DirectionAction, MetaAction, VelocityAction
from occvla.data.control_causes import control_causes, read_control_causes
from occvla.data.cot import (
    Cause,
    CauseKind,
    ControlMention,
    CoT,
    CoTConfig,
    ObjectMention,
    format_cot,
    parse_cot,
)
from occvla.data.errors import DataFormatError
from occvla.data.records import read_index, read_record

CONFIG = CoTConfig()
NOTHING = {"light": 0.0, "stop_sign": 0.0, "to_stop_line": 80.0, "limit_kmh": 50.0, "next_sign_kmh": 50.0,
           "next_sign_distance": 30.0}


def test_a_light_a_stop_sign_and_a_lower_limit_ahead_are_causes_and_nothing_else_is():
    assert control_causes(NOTHING, CONFIG) == ()
    red = control_causes({**NOTHING, "light": 3.0, "to_stop_line": 18.4}, CONFIG)
    assert red == (Cause(CauseKind.TRAFFIC_LIGHT, ControlMention(18, state="red")),)
    assert control_causes({**NOTHING, "light": 4.0, "to_stop_line": 5.0}, CONFIG)[0].subject.state == "red-amber"
    assert control_causes({**NOTHING, "light": 3.0, "to_stop_line": 41.0}, CONFIG) == ()  # beyond the lookahead
    assert control_causes({**NOTHING, "light": 3.0, "to_stop_line": -2.0}, CONFIG) == ()  # already over the line
    stop = control_causes({**NOTHING, "stop_sign": 1.0, "to_stop_line": 7.0}, CONFIG)
    assert stop == (Cause(CauseKind.STOP_SIGN, ControlMention(7)),)
    lower = control_causes({**NOTHING, "next_sign_kmh": 30.0, "next_sign_distance": 25.2}, CONFIG)
    assert lower == (Cause(CauseKind.SPEED_LIMIT, ControlMention(25, limit_kmh=30)),)


def test_control_causes_read_as_text_and_parse_back():
    causes = (Cause(CauseKind.TRAFFIC_LIGHT, ControlMention(18, state="amber")),
              Cause(CauseKind.TRAFFIC_LIGHT, ControlMention(3, state="red-amber")),
              Cause(CauseKind.STOP_SIGN, ControlMention(7)),
              Cause(CauseKind.SPEED_LIMIT, ControlMention(25, limit_kmh=30)),
              Cause(CauseKind.IN_EGO_LANE, ObjectMention("car", 12, "ahead", "moving")))
    cot = CoT(scene=(), history=None, causes=causes, action=MetaAction(VelocityAction.DECELERATE, DirectionAction.STOP))
    text = format_cot(cot)
    assert ("Reasoning: an amber light 18 m ahead and a red-amber light 3 m ahead and a stop sign 7 m ahead and "
            "a 30 km/h limit sign 25 m ahead and a car 12 m ahead (moving) in the ego lane, so") in text
    assert parse_cot(text) == cot


def test_a_malformed_truth_row_is_refused_naming_the_file_line_and_field(tmp_path):
    path = tmp_path / "synth_truth.jsonl"
    good = {"sample_token": "t0", "features": NOTHING}
    path.write_text(json.dumps(good) + "\n" + json.dumps({"sample_token": "t1", "features": {**NOTHING, "light": "red"}}) + "\n")
    with pytest.raises(DataFormatError, match=r"synth_truth.jsonl: line 2: field 'features.light' must be a finite number"):
        read_control_causes(path, CONFIG)
    path.write_text(json.dumps(good) + "\n" + json.dumps({"sample_token": "t1", "features": {**NOTHING, "light": 9.0}}) + "\n")
    with pytest.raises(DataFormatError, match=r"line 2: field 'features.light' must be one of"):
        read_control_causes(path, CONFIG)
    path.write_text(json.dumps(good) + "\nnot json\n")
    with pytest.raises(DataFormatError, match=r"line 2: not JSON"):
        read_control_causes(path, CONFIG)


def _occvla(*args) -> None:
    subprocess.run([sys.executable, "-m", "occvla.cli", *map(str, args)], check=True, capture_output=True)


def test_prepare_of_a_version_2_world_names_the_red_light_the_simulator_had_in_view(tmp_path):
    world, split = tmp_path / "world", tmp_path / "prep"
    # seed 4: scene 4's ego approaches a red light (tests/sim/test_drawn_boxes.py renders it)
    _occvla("synth", "--out", world, "--scenes", 5, "--frames-per-scene", 16, "--seed", 4, "--workers", 1,
            "--val-fraction", 0.0, "--world-version", 2, "--no-progress")
    _occvla("prepare", "--synthetic", world, "--split", "train", "--out", split, "--workers", 1)
    truth = {}
    for line in (world / "synth_truth.jsonl").read_text().splitlines():
        row = json.loads(line)
        truth[row["sample_token"]] = row["features"]
    named = expected = 0
    for entry in read_index(Path(split)).entries:
        target = read_record(Path(split), entry.sample_token).cot.target
        if not target:
            continue
        f = truth[entry.sample_token]
        if f["light"] == 3.0 and 0 < f["to_stop_line"] <= CONFIG.lookahead_m:
            expected += 1
            named += f"a red light {round(f['to_stop_line'])} m ahead" in target.split("\n")[2]
    assert expected >= 3 and named == expected
