"""The traffic-control causes a synthetic world of version 2 knows for each key frame: a light and
its state, a stop sign, a coming change of the posted limit, each as far ahead as the CoT looks.

nuScenes annotates no traffic lights, so real frames have none of these; the synthetic world writes the
state its cameras draw into `synth_truth.jsonl` (one row per key frame: `sample_token` and the visible
`features` of `sim.scenario_causal.causal_features`), and `prepare --synthetic` hands them to
`cot.build_cot`, so the chain of thought can say "a red light 18 m ahead, so the ego vehicle will
decelerate" where the images show one.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from occvla.data.cot import LIGHT_STATES, Cause, CauseKind, ControlMention, CoTConfig
from occvla.data.errors import DataFormatError
from occvla.sim.scenario_causal import LIGHT_CODES

TRUTH_FILE = "synth_truth.jsonl"
# the light's state as the features code it (0: no light in view)
_STATE_OF_CODE = {code: state.value.replace("_", "-") for state, code in LIGHT_CODES.items() if state is not None}
assert set(_STATE_OF_CODE.values()) == set(LIGHT_STATES)
_FIELDS = ("light", "stop_sign", "to_stop_line", "limit_kmh", "next_sign_kmh", "next_sign_distance")


def control_causes(features: dict[str, float], config: CoTConfig) -> tuple[Cause, ...]:
    """The causes one frame's features show: nearest first would reorder the CoT by noise; they are
    listed light, stop sign, limit."""
    out: list[Cause] = []
    ahead = features["to_stop_line"]
    if 0.0 < ahead <= config.lookahead_m:
        code = int(features["light"])
        if code:
            out.append(Cause(CauseKind.TRAFFIC_LIGHT, ControlMention(int(round(ahead)), state=_STATE_OF_CODE[code])))
        if features["stop_sign"]:
            out.append(Cause(CauseKind.STOP_SIGN, ControlMention(int(round(ahead)))))
    sign, limit = int(features["next_sign_kmh"]), int(round(features["limit_kmh"]))
    distance = features["next_sign_distance"]
    if sign and sign != limit and 0.0 < distance <= config.lookahead_m:
        out.append(Cause(CauseKind.SPEED_LIMIT, ControlMention(int(round(distance)), limit_kmh=sign)))
    return tuple(out)


def read_control_causes(path: Path, config: CoTConfig) -> dict[str, tuple[Cause, ...]]:
    """sample token -> its control causes, from a version-2 world's truth file; a malformed row is
    refused naming the file, the line and the field."""
    causes: dict[str, tuple[Cause, ...]] = {}
    with open(path) as fh:
        for line_no, line in enumerate(fh, 1):
            where = f"{path}: line {line_no}"
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DataFormatError(f"{where}: not JSON ({exc.msg})") from exc
            if not isinstance(row, dict) or not isinstance(row.get("sample_token"), str):
                raise DataFormatError(f"{where}: field 'sample_token' must be a string")
            features = row.get("features")
            if not isinstance(features, dict):
                raise DataFormatError(f"{where}: field 'features' must be an object")
            for name in _FIELDS:
                value = features.get(name)
                if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                    raise DataFormatError(f"{where}: field 'features.{name}' must be a finite number, got {value!r}")
            if int(features["light"]) not in (0, *_STATE_OF_CODE):
                raise DataFormatError(f"{where}: field 'features.light' must be one of {sorted(LIGHT_CODES.values())}, "
                                      f"got {features['light']!r}")
            causes[row["sample_token"]] = control_causes(features, config)
    return causes
