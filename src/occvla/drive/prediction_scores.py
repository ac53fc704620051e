"""NAVSIM-style non-reactive scores of a checkpoint's open-loop predictions (`occvla eval`'s
predictions.jsonl: each frame's 6 waypoints at 0.5 s in its ego frame) on the frames of a nuScenes
dataroot, real or synthetic, whose scenes are built by `nuscenes_scene` from the dataroot's records.

Per frame the prediction is tracked by the bicycle model from the logged ego's speed and scored
PDMS (v1) and EPDMS (v2, human-filtered by the logged ego's own plan on that frame); EP is
normalised by the rule-based expert (privileged: it reads the agents' logged futures), which is
scored beside it, as is the logged ego (the human row, unfiltered). EC compares a frame's plan with
the same policy's plan one key frame earlier, where that frame was predicted too. Frames without 6
later key frames (the end of each scene) have no 3 s future to score against and are counted, not
scored. No traffic-light state on nuScenes: TLC is 1 throughout. PDMS here is NAVSIM-style on our
inputs, not a NAVSIM leaderboard number.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from occvla.constants import FUTURE_STEPS
from occvla.drive.expert import expert_plan
from occvla.drive.nuscenes_scene import LoggedFrame, NuScenesScenes
from occvla.metrics.epdms import EPDMSubScores, human_filtered, score_plan_extended
from occvla.metrics.pdm_score import PDMSubScores, score_plan
from occvla.metrics.plan_tracking import TrackedStates, track_plan

ROWS = ("prediction", "expert", "logged ego (human)")
V1_FIELDS = ("nc", "dac", "ttc", "ep", "c")
V2_FIELDS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


class PredictionsError(ValueError):
    """A predictions file that cannot be scored on this dataroot (the message names the line and field)."""


@dataclass(frozen=True)
class Prediction:
    sample_token: str
    waypoints_T2: np.ndarray  # (6, 2) metres, the frame's ego frame


@dataclass(frozen=True)
class FrameScores:
    sample_token: str
    scene_name: str
    frame_index: int
    v1: dict[str, PDMSubScores]  # by row
    v2: dict[str, EPDMSubScores]


def read_predictions(path: Path) -> list[Prediction]:
    out, seen = [], set()
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path} line {n}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise PredictionsError(f"{where}: not JSON ({exc})") from exc
        token = row.get("sample_token") if isinstance(row, dict) else None
        if not isinstance(token, str) or not token:
            raise PredictionsError(f"{where}: field 'sample_token' must be a non-empty string")
        if token in seen:
            raise PredictionsError(f"{where}: sample {token!r} is predicted twice")
        seen.add(token)
        try:
            waypoints = np.asarray(row.get("waypoints"), dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PredictionsError(f"{where}: field 'waypoints' is not a list of numbers ({exc})") from exc
        if waypoints.shape != (FUTURE_STEPS, 2) or not np.isfinite(waypoints).all():
            raise PredictionsError(f"{where}: field 'waypoints' must be {FUTURE_STEPS} finite (x, y) pairs, "
                                   f"got shape {waypoints.shape}")
        out.append(Prediction(token, waypoints))
    if not out:
        raise PredictionsError(f"{path}: no predictions")
    return out


def check_tokens(predictions: list[Prediction], scenes: NuScenesScenes, split_scenes: set[str], path: Path) -> None:
    """Every predicted sample is a key frame of a scene of the split (else the file is of another dataroot)."""
    for p in predictions:
        try:
            sample = scenes.nusc.get("sample", p.sample_token)
        except KeyError:
            raise PredictionsError(f"{path}: sample {p.sample_token!r} is not a key frame of the dataroot "
                                   f"{scenes.dataroot}") from None
        name = scenes.nusc.get("scene", sample["scene_token"])["name"]
        if name not in split_scenes:
            raise PredictionsError(f"{path}: sample {p.sample_token!r} is of scene {name}, which is not in the split")


def score_predictions(predictions: list[Prediction], scenes: NuScenesScenes) -> tuple[list[FrameScores], int]:
    """(the scores of every predicted frame with a full future, in scene and time order; how many lacked one)."""
    frames: list[tuple[LoggedFrame, Prediction]] = []
    unscored = 0
    for p in predictions:
        try:
            frames.append((scenes.frame(p.sample_token), p))
        except ValueError as exc:
            if "no full 3 s future" not in str(exc):
                raise
            unscored += 1
    frames.sort(key=lambda fp: (fp[0].scene_name, fp[0].frame_index))
    out: list[FrameScores] = []
    previous: dict[str, TrackedStates] = {}
    last: tuple[str, int] | None = None
    for frame, p in frames:
        if last != (frame.scene_name, frame.frame_index - 1):
            previous = {}  # EC needs the plan of the key frame just before, in the same scene
        context, speed = frame.scene, frame.speed_mps
        expert = expert_plan(context, speed)
        states = {"prediction": track_plan(p.waypoints_T2, speed), "expert": expert.best.states,
                  "logged ego (human)": track_plan(frame.plan_T2, speed)}
        expert_v2 = score_plan_extended(states["expert"], context, expert.best.progress_m, frame.history)
        norm_v1 = expert.normaliser_progress_m
        norm_v2 = expert.best.progress_m if expert_v2.multiplicative > 0 else 0.0
        human = score_plan_extended(states["logged ego (human)"], context, norm_v2, frame.history,
                                    previous.get("logged ego (human)"))
        v1, v2 = {}, {}
        for name, tracked in states.items():
            v1[name] = score_plan(tracked, context, norm_v1)
            raw = human if name == "logged ego (human)" else score_plan_extended(
                tracked, context, norm_v2, frame.history, previous.get(name))
            v2[name] = raw if name == "logged ego (human)" else human_filtered(raw, human)
        out.append(FrameScores(p.sample_token, frame.scene_name, frame.frame_index, v1, v2))
        previous, last = states, (frame.scene_name, frame.frame_index)
    return out, unscored


def frame_record(scores: FrameScores) -> dict:
    """One line of the per-frame JSONL."""
    def sub(s, fields):
        return {f: getattr(s, f) for f in fields}
    return {"sample_token": scores.sample_token, "scene": scores.scene_name, "frame": scores.frame_index,
            **{row: {"pdms": scores.v1[row].pdms, "epdms": scores.v2[row].epdms, "v1": sub(scores.v1[row], V1_FIELDS),
                     "v2": sub(scores.v2[row], V2_FIELDS)} for row in ROWS}}


def summary(scores: list[FrameScores]) -> dict:
    def mean(values):
        defined = [v for v in values if v is not None]
        return round(float(np.mean(defined)), 4) if defined else math.nan
    return {
        "pdms": {r: {"PDMS": mean([s.v1[r].pdms for s in scores]),
                     **{f.upper(): mean([getattr(s.v1[r], f) for s in scores]) for f in V1_FIELDS}} for r in ROWS},
        "epdms": {r: {"EPDMS": mean([s.v2[r].epdms for s in scores]),
                      **{f.upper(): mean([getattr(s.v2[r], f) for s in scores]) for f in V2_FIELDS},
                      "EC frames": sum(s.v2[r].ec is not None for s in scores)} for r in ROWS},
    }


def summary_markdown(table: dict, header: str) -> str:
    lines = ["# NAVSIM-style scores of open-loop predictions (non-reactive)", "", header, ""]
    for key, title in (("pdms", "PDMS (v1)"), ("epdms", "EPDMS (v2; the prediction and the expert human-filtered)")):
        rows = table[key]
        cols = list(next(iter(rows.values())))
        lines += [title, "", "| row | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for name, row in rows.items():
            lines.append(f"| {name} | " + " | ".join(f"{row[c]:.3f}" if isinstance(row[c], float) else str(row[c])
                                                    for c in cols) + " |")
        lines.append("")
    return "\n".join(lines)
