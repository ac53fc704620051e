"""NAVSIM v2's extended PDM score (EPDMS) of one tracked plan, and its human filter.

    EPDMS = NC x DAC x DDC x TLC x (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16

(NAVSIM's `PDMScorerConfig`: progress 5, ttc 5, lane keeping 2, history comfort 2, two-frame extended
comfort 2). Where EC is undefined (no plan of the same policy one key frame earlier) its weight is
left out and the rest are divided by 14, as NAVSIM's `compute_final_scores` does for such frames.

The human filter (NAVSIM's `human_penalty_filter`): every sub-score the logged (human) trajectory
scores 0 on the same frame is set to 1 for the scored plan, since the frame itself makes it
unreachable (a map whose lanes disagree with where people drive, a light the data has wrong). Like
NAVSIM, the filter reads every sub-score but EC, which NAVSIM adds only after filtering.

EP here is the plan's normalised progress whether or not it passed the multiplicative checks (the
EPDMS is 0 then anyway); v1's `PDMSubScores.ep` zeroes it instead. PDMS and EPDMS are different
scores and are never reported in one column.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from occvla.metrics.pdm_lanes import driving_direction_compliance, lane_keeping
from occvla.metrics.pdm_score import (
    ScoringScene,
    drivable_area_compliance,
    ego_progress,
    no_at_fault_collision,
    route_progress_m,
    time_to_collision,
)
from occvla.metrics.pdm_traffic_light import traffic_light_compliance
from occvla.metrics.plan_extended_comfort import history_comfort, two_frame_extended_comfort
from occvla.metrics.plan_tracking import TrackedStates

EPDMS_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0, "ec": 2.0}
MULTIPLICATIVE = ("nc", "dac", "ddc", "tlc")
HUMAN_FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")


@dataclass(frozen=True)
class EPDMSubScores:
    nc: float
    dac: float
    ddc: float
    tlc: float
    ep: float
    ttc: float
    lk: float
    hc: float
    ec: float | None  # None: no earlier plan to compare with; EPDMS then leaves EC's weight out

    @property
    def multiplicative(self) -> float:
        return self.nc * self.dac * self.ddc * self.tlc

    @property
    def epdms(self) -> float:
        terms = {k: getattr(self, k) for k in EPDMS_WEIGHTS if getattr(self, k) is not None}
        weighted = sum(EPDMS_WEIGHTS[k] * v for k, v in terms.items()) / sum(EPDMS_WEIGHTS[k] for k in terms)
        return self.multiplicative * weighted


def score_plan_extended(states: TrackedStates, scene: ScoringScene, expert_progress_m: float,
                        history: TrackedStates | None = None,
                        previous: TrackedStates | None = None) -> EPDMSubScores:
    """Every v2 sub-score of one tracked plan, before the human filter.

    `expert_progress_m`: the expert's route progress on this frame (EP's normaliser, with the plan's own);
    `history`: the logged ego's past at 10 Hz ending at t = 0 (HC); `previous`: this policy's plan one key
    frame earlier, tracked (EC)."""
    progress = route_progress_m(states.xy_T2, scene.route_xy)
    return EPDMSubScores(
        nc=no_at_fault_collision(states, scene),
        dac=drivable_area_compliance(states, scene),
        ddc=driving_direction_compliance(states, scene.lanes, scene.route_xy, scene.intersection),
        tlc=traffic_light_compliance(states, scene.red_lights),
        ep=ego_progress(progress, expert_progress_m),
        ttc=time_to_collision(states, scene),
        lk=lane_keeping(states, scene.lanes, scene.route_xy, scene.intersection),
        hc=history_comfort(states, history),
        ec=two_frame_extended_comfort(states, previous),
    )


def human_filtered(scores: EPDMSubScores, human: EPDMSubScores) -> EPDMSubScores:
    """`scores` with every sub-score the human's plan fails (scores 0) on the same frame set to 1."""
    return dataclasses.replace(scores, **{k: 1.0 for k in HUMAN_FILTERED if getattr(human, k) == 0.0})
