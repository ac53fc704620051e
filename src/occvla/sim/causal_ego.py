"""The ego of the causal world (world version 2): every speed change has a cause the cameras show.

Longitudinal control is the Intelligent Driver Model the other agents drive with, against the
nearest of: the lead vehicle in the ego's lane, and stop points — a static blocker, pedestrians
on or entering the zebra, a red (or amber, when stopping is comfortable) light, a stop sign until
the ego has stood at its line. The desired speed is the posted limit (a sign the ego has passed, or
a lower one ahead it slows down for), capped before a turn by the arc's speed. There are no hidden
per-scene targets, no fixed-magnitude modes and no hold timers (the world review measured those as
the reason the old ego's decisions could not be seen).

Lateral: the route is the painted arrow of the lane the ego drives in (it never changes lane for a
route); it changes lane only around something visible — a static blocker, or a truck or bus (the
world's slow classes) ahead.

The geometry (lane-change curve, turn arcs, the step log the intent is read from) is `Ego`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from occvla.constants import EGO_LENGTH_M, KEYFRAME_DT_S
from occvla.sim.agents import BUS, LANE_HALF_CORRIDOR_M, TRUCK, Agent, Motion
from occvla.sim.ego import (
    CROSSWALK_HALF_WIDTH_M,
    LC_DURATION_S,
    LC_MIN_LENGTH_M,
    ROUTE_LC_DEADLINE_M,
    TURN_ARC_LEAD_M,
    TURN_SPEED_MPS,
    TURN_WAIT_BEFORE_ARC_M,
    Ego,
    LaneChange,
)
from occvla.sim.traffic_control import STOP_SIGN_STAND_S, Controls, LightState, light_holds

# The ego's IDM: a little firmer than the agents' (nuScenes' ego accelerates at up to ~1.5 m/s²
# and brakes comfortably at ~2 m/s²).
EGO_IDM_ACCEL = 1.5
EGO_IDM_DECEL = 2.0
EGO_IDM_HEADWAY_S = 1.5
EGO_IDM_MIN_GAP_M = 2.5
EGO_MAX_DECEL = 6.0
STOP_POINT_GAP_M = 1.0  # bumper stops this far before a stop line / zebra edge
SIGN_ANTICIPATION_DECEL = 0.8  # slows for a lower limit ahead at this rate, reaching it at the sign
TURN_ANTICIPATION_DECEL = 1.0
OVERSPEED_GAIN_PER_S = 2.0
REACT_RANGE_M = 80.0  # what the ego reacts to: within this distance ahead (drawn beyond the grid)
SLOW_CLASSES = (TRUCK.category, BUS.category)
OVERTAKE_REACT_M = 60.0
OVERTAKE_MIN_SPEED_MPS = 3.0  # slower than version 1's 6 m/s: a blocker is passed, not queued behind
BLOCKER_ROOM_M = 4.0  # waits this far behind a blocker: room to steer around it from standstill
PED_ZEBRA_APPROACH_M = 1.5  # a pedestrian this close to the kerb, heading across, counts as crossing


def ego_idm(v: float, v0: float, gap: float | None, v_lead: float) -> float:
    if v <= v0:
        a_free = EGO_IDM_ACCEL * (1.0 - (v / max(v0, 0.1)) ** 4)
    else:
        # above the desired speed (a lower limit or a turn ahead): IDM's free term would shed the
        # excess at a few tenths of m/s², lagging the profile; a driver brakes to it
        a_free = -min(EGO_IDM_DECEL, OVERSPEED_GAIN_PER_S * (v - v0))
    if gap is None:
        return a_free
    free = a_free / EGO_IDM_ACCEL
    s_star = EGO_IDM_MIN_GAP_M + max(0.0, v * EGO_IDM_HEADWAY_S
                                     + v * (v - v_lead) / (2 * math.sqrt(EGO_IDM_ACCEL * EGO_IDM_DECEL)))
    return max(-EGO_MAX_DECEL, EGO_IDM_ACCEL * (free - (s_star / max(gap, 0.1)) ** 2))


@dataclass
class StopCause:
    """Why the ego slows (or stands): the nearest constraint, as the chain of thought may name it."""

    kind: str  # lead, blocker, pedestrian, red_light, amber_light, stop_sign, yield, speed_limit, turn
    distance_m: float


@dataclass
class CausalEgo(Ego):
    controls: Controls = field(default_factory=lambda: Controls(()))
    t_s: float = 0.0
    stood_at_stop_s: float = 0.0
    stop_sign_done: bool = False
    through_on_amber: bool = False  # amber came too late to stop comfortably: the ego clears the line
    cause: StopCause | None = None

    # --- what the ego reacts to ----------------------------------------------------------------
    def desired_speed(self) -> tuple[float, StopCause | None]:
        """The limit in force, lowered ahead of a lower limit sign and of the turn arc."""
        c = self.controls
        v0 = c.limit_at(self.x)
        cause = None
        nxt = c.next_sign(self.x)
        if nxt is not None and nxt.limit_mps < v0 and nxt.x - self.x < REACT_RANGE_M:
            ahead = nxt.x - self.x
            v_sign = math.sqrt(nxt.limit_mps**2 + 2 * SIGN_ANTICIPATION_DECEL * ahead)
            if v_sign < v0:
                v0, cause = v_sign, StopCause("speed_limit", ahead)
        arc = self._arc()
        if self.phase == "arc":
            v0, cause = min(v0, TURN_SPEED_MPS), StopCause("turn", 0.0)
        elif arc is not None and self.phase == "main":
            to_arc = max(arc[0] - self.x, 0.0)
            v_turn = math.sqrt(TURN_SPEED_MPS**2 + 2 * TURN_ANTICIPATION_DECEL * to_arc)
            if v_turn < v0:
                v0, cause = v_turn, StopCause("turn", to_arc)
        return v0, cause

    def front_x(self) -> float:
        """The front bumper's x along the main road (the ego may be turning already: right-turn arcs
        start a few metres before the stop line)."""
        return self.x + EGO_LENGTH_M / 2 * math.cos(self.yaw)

    def stop_points(self, agents: list[Agent]) -> list[StopCause]:
        """Distances (bumper to point) of every point the ego must stop before, nearest first."""
        if self.phase == "cross":
            return []
        lay, c = self.layout, self.controls
        front = self.front_x()
        out: list[StopCause] = []
        if self.phase == "main":
            lane_y = self.y if self.lc is None else self.lc.y_to
            gap, _, static = self.lead(lane_y, agents)
            if gap is not None and static and gap < REACT_RANGE_M and not self._can_pass(agents):
                out.append(StopCause("blocker", gap - BLOCKER_ROOM_M))
            zebra_near = lay.crosswalk_x - CROSSWALK_HALF_WIDTH_M
            if 0.0 < zebra_near - front < REACT_RANGE_M and self.crosswalk_blocked(agents):
                out.append(StopCause("pedestrian", zebra_near - front - STOP_POINT_GAP_M))
        if lay.intersection_x is not None:
            line = lay.intersection_entry_x() - STOP_POINT_GAP_M
            ahead = line - front
            if c.light is not None and 0.0 < ahead < REACT_RANGE_M and not self.through_on_amber:
                if light_holds(c.light, self.t_s, self.v, ahead):
                    state = c.light.state(self.t_s)
                    out.append(StopCause("red_light" if state.must_stop else "amber_light", ahead))
            if c.stop_sign is not None and not self.stop_sign_done and -0.5 < ahead < REACT_RANGE_M:
                out.append(StopCause("stop_sign", max(ahead, 0.0)))
            arc = self._arc() if self.phase == "main" else None
            if arc is not None and self.turn_conflict(agents, arc):  # oncoming traffic / a cyclist beside the arc
                out.append(StopCause("yield", arc[0] - self.x - TURN_WAIT_BEFORE_ARC_M))
        return sorted(out, key=lambda s: s.distance_m)

    def stop_distance(self, agents: list[Agent]) -> float | None:
        stops = self.stop_points(agents)
        return stops[0].distance_m if stops else None

    # --- policy --------------------------------------------------------------------------------
    def _commit_on_amber(self) -> None:
        """Amber too late to stop comfortably: the ego goes through and keeps going on the red that
        follows (it clears the line within the amber: 3 m/s² from 13.9 m/s needs 32 m, 2.3 s)."""
        c, lay = self.controls, self.layout
        if c.light is None or lay.intersection_x is None or self.phase == "cross":
            self.through_on_amber = False
            return
        ahead = lay.intersection_entry_x() - STOP_POINT_GAP_M - self.front_x()
        if ahead <= 0.0:
            self.through_on_amber = False
        elif c.light.state(self.t_s) == LightState.AMBER and not light_holds(c.light, self.t_s, self.v, ahead):
            self.through_on_amber = True

    def _choose_accel(self, agents: list[Agent]) -> float:
        self._commit_on_amber()
        v0, cause = self.desired_speed()
        accel = ego_idm(self.v, v0, None, 0.0)
        if self.phase == "main":
            gap, v_lead, static = self.lead(self.y if self.lc is None else self.lc.y_to, agents)
            if gap is not None and not static and gap < REACT_RANGE_M:
                a_lead = ego_idm(self.v, v0, gap, v_lead)
                if a_lead < accel - 1e-9:
                    accel, cause = a_lead, StopCause("lead", gap)
        for stop in self.stop_points(agents):
            a_stop = ego_idm(self.v, v0, max(stop.distance_m + EGO_IDM_MIN_GAP_M, 0.1), 0.0)
            if a_stop < accel - 1e-9:
                accel, cause = a_stop, stop
        self.cause = cause
        if self.v < 0.3 and accel < 0:
            return -EGO_MAX_DECEL  # come to rest (advance() stops at 0) rather than creep at mm/s
        return accel

    def _maybe_change_lane(self, agents: list[Agent]) -> None:
        """Overtake a static blocker or a truck / bus ahead when a neighbouring lane is free."""
        lay = self.layout
        if self.phase != "main" or self.lc is not None or self.lc_cooldown > 0:
            return
        gap, _, static = self.lead(self.y, agents)
        waiting_behind_blocker = static and gap is not None and gap < BLOCKER_ROOM_M + 2.0
        if self.v < OVERTAKE_MIN_SPEED_MPS and not waiting_behind_blocker:
            return
        target = self._pass_target(agents)
        if target is not None:
            self.lc = LaneChange(lay.forward_lane_y(self.lane), lay.forward_lane_y(target))
            self._lc_target = target

    def _pass_target(self, agents: list[Agent]) -> int | None:
        """The free neighbouring lane to pass the lead in, if the lead is a blocker or a truck / bus
        within OVERTAKE_REACT_M and the intersection is not close (near it the ego keeps the lane,
        and with it the route its arrow shows)."""
        lay = self.layout
        if self.phase != "main" or self.lc is not None:
            return None
        length = max(self.v * LC_DURATION_S, LC_MIN_LENGTH_M)
        if lay.intersection_x is not None:
            to_entry = lay.intersection_entry_x() - self.x
            if -TURN_ARC_LEAD_M - 20.0 <= to_entry < length + ROUTE_LC_DEADLINE_M + TURN_ARC_LEAD_M:
                return None
        lead = self.lead_agent(agents)
        if lead is None:
            return None
        agent, gap = lead
        blocker = agent.motion == Motion.PARKED
        slow = agent.cls.category in SLOW_CLASSES and agent.motion == Motion.LANE
        if not (blocker or slow) or gap > (REACT_RANGE_M if blocker else OVERTAKE_REACT_M):
            return None
        for cand in (self.lane - 1, self.lane + 1):  # prefer passing on the left
            if 0 <= cand < lay.n_forward and self.lane_free(cand, agents):
                return cand
        return None

    def _can_pass(self, agents: list[Agent]) -> bool:
        """Will the ego pass the blocker ahead (so it need not stop for it)?"""
        return self.lc is not None or (self.lc_cooldown <= 0 and self._pass_target(agents) is not None)

    def lead_agent(self, agents: list[Agent]) -> tuple[Agent, float] | None:
        """(agent, bumper gap) of the nearest vehicle or object ahead in the ego's lane (no pedestrians:
        the zebra's are stop points); `Ego.lead` gives its gap and speed only."""
        best = None
        for a in agents:
            if a.motion == Motion.SIDEWALK or a.motion == Motion.CROSSING:
                continue
            if a.motion == Motion.LANE and (a.axis != 0 or a.direction < 0):
                continue
            if abs(a.y - self.y) > LANE_HALF_CORRIDOR_M:
                continue
            gap = a.x - self.x - EGO_LENGTH_M / 2 - a.length / 2
            if a.x > self.x and (best is None or gap < best[1]):
                best = (a, gap)
        return best

    def step(self, agents: list[Agent]) -> None:
        super().step(agents)
        self.t_s += KEYFRAME_DT_S
        c = self.controls
        if c.stop_sign is not None and not self.stop_sign_done and self.layout.intersection_x is not None:
            ahead = self.layout.intersection_entry_x() - STOP_POINT_GAP_M - self.front_x()
            if self.v < 0.1 and ahead < 3.0:
                self.stood_at_stop_s += KEYFRAME_DT_S
                if self.stood_at_stop_s >= STOP_SIGN_STAND_S:
                    self.stop_sign_done = True
