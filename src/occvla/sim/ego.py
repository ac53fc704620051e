"""The ego vehicle: a rule policy on 3D geometry -> a meta action -> a kinematic path.

Every key-frame step (0.5 s) the policy looks at distances and speeds around it — the lead
object in its lane (near, slow, or static = a blocked lane), free adjacent lanes, pedestrians on
the crosswalk ahead, its route at the intersection (given by the painted arrow of the lane it has
to be in) — and picks a longitudinal mode (accelerate / maintain / decelerate with fixed
magnitudes, held for a minimum time) and a lateral manoeuvre (keep lane, change lane, turn).
The path is a lane centreline, a cosine lane-change curve laid out in space, or a circular turn
arc; speed is integrated with constant acceleration inside each step.

Each step is logged (`StepLog`) so that `occvla.sim.intent` can read the ground-truth intent
from what the ego executed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from occvla.constants import EGO_LENGTH_M, KEYFRAME_DT_S
from occvla.core.meta_action import DirectionAction
from occvla.sim.agents import LANE_HALF_CORRIDOR_M, Agent, Motion, advance
from occvla.sim.world import CROSSWALK_HALF_WIDTH_M, LANE_WIDTH_M, Layout, Turn

# Longitudinal modes: one magnitude each, so "how many steps of the window" maps to a net speed
# change the labeller can threshold (see labeller.py).
ACCEL_MPS2 = 1.0
DECEL_MPS2 = 1.5
EMERGENCY_DECEL_MPS2 = 4.0  # only when the comfortable magnitude cannot stop in time
MIN_MODE_HOLD_STEPS = 4  # 2 s: a chosen mode is kept unless safety needs braking
SPEED_TOLERANCE_MPS = 0.5
TURN_SPEED_MPS = 5.0
FOLLOW_GAP_BASE_M = 5.0
FOLLOW_HEADWAY_S = 1.5
FOLLOW_GAP_SLACK_M = 8.0
CLOSE_GAP_FRACTION = 0.7  # closer than this fraction of the following gap: brake at once
STOP_MARGIN_M = 4.0
LEAD_BRAKE_ASSUMED_MPS2 = 3.0  # how hard a lead vehicle may brake, for the ego's following distance
TURN_CONFLICT_LOOKAHEAD_M = 30.0
TURN_WAIT_BEFORE_ARC_M = 1.0
ONCOMING_CLEAR_S = 5.0  # a left turn waits while oncoming traffic is this close in time, at least
# ... and while it arrives before the ego has driven its turn arc (from where it is, at the turn speed) and
# this margin more: a 12-13 m arc at the 5 m/s turn speed alone takes 4 s, so a fixed 5 s gap let the ego
# start turns that an oncoming bus reached while the ego was still in its lane (world 1 seed 3 scene 7).
ONCOMING_MARGIN_S = 1.5
CREEP_SPEED_MPS = 1.0
CREEP_STOP_RANGE_M = 10.0  # stop this far before an obstacle / crosswalk edge
# Lane changes
LC_DURATION_S = 2.5
LC_MIN_LENGTH_M = 15.0
LC_MIN_SPEED_MPS = 6.0  # keeps the ego's tilt in a lane change under ~20 deg
LC_COOLDOWN_STEPS = 12  # 6 s between lane changes so one window never holds two
LC_LOOK_BEHIND_M = 15.0
LC_LOOK_AHEAD_M = 30.0
LC_STATIC_LOOK_AHEAD_M = 60.0
BLOCKER_REACT_M = 45.0
SLOW_LEAD_MARGIN_MPS = 3.0
SLOW_LEAD_REACT_M = 30.0
ROUTE_LC_DEADLINE_M = 25.0  # lane changes must end this far before the intersection
ROUTE_COMMIT_M = 150.0
TURN_ARC_LEAD_M = 15.0  # turn arcs start up to this far before the stop line (left turns, wide radius)  # within this distance of the intersection the ego keeps its route lane
# Turn arcs
RIGHT_TURN_RADIUS_M = 7.0
LEFT_TURN_MIN_RADIUS_M = 9.0
CRAWL_SPEED_MPS = 0.5  # "barely moves": a crawl in a queue counts as standing (StepLog.stopped)
# Pedestrians on the crosswalk block the ego's half of the road until they have passed this y.
PED_CLEAR_Y_M = 1.0


@dataclass
class LaneChange:
    """A cosine lateral profile over LC_DURATION_S; progress is by time, so it always completes."""

    y_from: float
    y_to: float
    elapsed_s: float = 0.0

    def offset(self, speed: float) -> tuple[float, float]:
        """(y, yaw) at the current progress, for forward speed `speed`."""
        u = min(self.elapsed_s / LC_DURATION_S, 1.0)
        dy = self.y_to - self.y_from
        y = self.y_from + dy * (1 - math.cos(math.pi * u)) / 2
        lateral_speed = dy * math.pi / (2 * LC_DURATION_S) * math.sin(math.pi * u)
        return y, math.atan2(lateral_speed, max(speed, LC_MIN_SPEED_MPS / 2))

    @property
    def done(self) -> bool:
        return self.elapsed_s >= LC_DURATION_S - 1e-9


@dataclass
class StepLog:
    accel: float
    dv: float  # speed change over the step (differs from accel * dt when the ego comes to rest)
    stopped: bool  # at rest or crawling (<= CRAWL_SPEED_MPS) over the whole step
    lane_cross: DirectionAction | None  # a lane boundary was crossed during this step
    turn_mid: DirectionAction | None  # the turn arc's midpoint was passed during this step ...
    turn_mid_frac: float = 0.0  # ... at this fraction of the step


@dataclass
class Ego:
    layout: Layout
    lane: int
    v: float
    v_des: float
    route: Turn
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    phase: str = "main"  # main -> arc -> cross
    lc: LaneChange | None = None
    lc_cooldown: int = 0
    mode: int = 0  # -1 / 0 / +1
    mode_hold: int = 0
    arc_len: float = 0.0  # distance travelled on the arc
    cross_len: float = 0.0  # distance travelled on the crossing road
    log: list[StepLog] = field(default_factory=list)
    poses: list[tuple[float, float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.y = self.layout.forward_lane_y(self.lane)
        self.poses.append((self.x, self.y, self.yaw))

    # --- geometry of the planned turn ----------------------------------------------------------
    def _arc(self) -> tuple[float, float, float] | None:
        """(arc start x, radius, side +1 left / -1 right) of the route's turn, if any."""
        lay = self.layout
        if lay.intersection_x is None or self.route not in (Turn.LEFT, Turn.RIGHT):
            return None
        if lay.lane_turns[self.lane] != self.route or self.lc is not None:
            return None
        y0 = lay.forward_lane_y(self.lane)
        if self.route == Turn.RIGHT:
            radius = RIGHT_TURN_RADIUS_M
            return lay.intersection_x - 0.5 * LANE_WIDTH_M - radius, radius, -1.0
        radius = max(LEFT_TURN_MIN_RADIUS_M, lay.road_left_y - y0 + 1.5)
        return lay.intersection_x + 0.5 * LANE_WIDTH_M - radius, radius, 1.0

    def as_obstacle(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, EGO_LENGTH_M, self.v)

    # --- perception ------------------------------------------------------------------------------
    def lead(self, lane_y: float, agents: list[Agent]) -> tuple[float | None, float, bool]:
        """(gap, speed, static) of the nearest object ahead in the lane at y = lane_y."""
        best = (None, 0.0, False)
        for a in agents:
            if a.motion == Motion.SIDEWALK or (a.motion == Motion.LANE and (a.axis != 0 or a.direction < 0)):
                continue
            if abs(a.y - lane_y) > LANE_HALF_CORRIDOR_M:
                continue
            ahead = a.x - self.x
            if ahead <= 0:
                continue
            gap = ahead - EGO_LENGTH_M / 2 - a.length / 2
            if best[0] is None or gap < best[0]:
                best = (gap, a.v, a.motion == Motion.PARKED)
        return best

    def lane_free(self, lane: int, agents: list[Agent]) -> bool:
        lane_y = self.layout.forward_lane_y(lane)
        for a in agents:
            if a.motion == Motion.SIDEWALK or abs(a.y - lane_y) > LANE_HALF_CORRIDOR_M:
                continue
            rel = a.x - self.x
            reach = LC_STATIC_LOOK_AHEAD_M if a.motion == Motion.PARKED else LC_LOOK_AHEAD_M
            if -LC_LOOK_BEHIND_M <= rel <= reach:
                return False
        return True

    def crosswalk_blocked(self, agents: list[Agent]) -> bool:
        lay = self.layout
        if self.x + EGO_LENGTH_M / 2 > lay.crosswalk_x - CROSSWALK_HALF_WIDTH_M:
            return False  # already on or past it
        for a in agents:
            if a.motion != Motion.CROSSING or not a.started:
                continue
            heading_right = a.cross_to_y < a.y
            if heading_right and a.y > lay.road_right_y - 0.5:
                return True
            if not heading_right and a.y < PED_CLEAR_Y_M:
                return True
        return False

    # --- policy --------------------------------------------------------------------------------
    def _maybe_change_lane(self, agents: list[Agent]) -> None:
        lay = self.layout
        if self.phase != "main" or self.lc is not None or self.lc_cooldown > 0 or self.v < LC_MIN_SPEED_MPS:
            return
        length = max(self.v * LC_DURATION_S, LC_MIN_LENGTH_M)
        to_entry = None if lay.intersection_x is None else lay.intersection_entry_x() - self.x
        if to_entry is not None and to_entry >= -TURN_ARC_LEAD_M and to_entry < length + ROUTE_LC_DEADLINE_M + TURN_ARC_LEAD_M:
            return  # a lane change must end before any turn arc can start
        target = None
        route_lane = None
        if to_entry is not None and to_entry > 0 and self.route != Turn.NONE:
            matches = [i for i, t in enumerate(lay.lane_turns) if t == self.route]
            route_lane = min(matches, key=lambda i: abs(i - self.lane)) if matches else None
        gap, v_lead, static = self.lead(lay.forward_lane_y(self.lane), agents)
        blocked = gap is not None and static and gap < BLOCKER_REACT_M
        slow = gap is not None and not static and gap < SLOW_LEAD_REACT_M and v_lead < self.v_des - SLOW_LEAD_MARGIN_MPS
        if route_lane is not None and route_lane != self.lane and not blocked:
            step = 1 if route_lane > self.lane else -1
            target = self.lane + step
        elif blocked or slow:
            committed = route_lane is not None and to_entry is not None and to_entry < ROUTE_COMMIT_M
            for cand in (self.lane - 1, self.lane + 1):  # prefer passing on the left
                if 0 <= cand < lay.n_forward and not (committed and not blocked and cand != route_lane):
                    if self.lane_free(cand, agents):
                        target = cand
                        break
        if target is None or not self.lane_free(target, agents):
            return
        self.lc = LaneChange(lay.forward_lane_y(self.lane), lay.forward_lane_y(target))
        self._lc_target = target

    def stop_distance(self, agents: list[Agent]) -> float | None:
        """Distance to the nearest point the ego must stop before, if any."""
        lay = self.layout
        stops = []
        if self.phase == "main":
            # mid lane change only the target lane matters: the ego is leaving the other one
            lanes_y = [self.y] if self.lc is None else [self.lc.y_to]
            for lane_y in lanes_y:
                gap, v_lead, static = self.lead(lane_y, agents)
                if gap is not None and (static or v_lead < CRAWL_SPEED_MPS):
                    stops.append(gap - STOP_MARGIN_M)
                elif gap is not None:
                    # the lead may brake: keep room to stop behind wherever it could stop, once
                    # that point is within the ego's own braking distance (else following handles it)
                    room = gap + v_lead**2 / (2 * LEAD_BRAKE_ASSUMED_MPS2) - STOP_MARGIN_M
                    if room < self.v**2 / (2 * DECEL_MPS2) + self.v * 2 * KEYFRAME_DT_S:
                        stops.append(room)
            if self.crosswalk_blocked(agents):
                stops.append(lay.crosswalk_x - CROSSWALK_HALF_WIDTH_M - EGO_LENGTH_M / 2 - self.x - STOP_MARGIN_M / 2)
            arc = self._arc()
            if arc is not None and self.turn_conflict(agents, arc):
                stops.append(arc[0] - self.x - TURN_WAIT_BEFORE_ARC_M)
        return min(stops) if stops else None

    def turn_conflict(self, agents: list[Agent], arc: tuple[float, float, float]) -> bool:
        """Must the ego wait before its turn? Left: oncoming traffic reaches the intersection soon;
        right: something moving on the right shoulder / lane beside the arc."""
        lay = self.layout
        cx, _, side = arc
        if cx - self.x > TURN_CONFLICT_LOOKAHEAD_M:
            return False
        assert lay.intersection_x is not None
        for a in agents:
            if a.motion != Motion.LANE or a.axis != 0:
                continue
            if side > 0 and a.direction < 0 and a.x > lay.intersection_x - lay.cross_half_width:
                # its front, not its centre, arrives first (a bus's is 5.5 m ahead of it)
                arrives_s = (a.x - a.length / 2 - lay.intersection_x) / max(a.v, 0.1)
                if arrives_s < max(ONCOMING_CLEAR_S, self._left_turn_clear_s(arc) + ONCOMING_MARGIN_S):
                    return True  # not yet through the intersection and arriving before the ego is across
            if side < 0 and a.direction > 0 and a.y < self.y - 1.0 and cx - EGO_LENGTH_M < a.x < lay.intersection_x + 2.0:
                return True
        return False

    def _left_turn_clear_s(self, arc: tuple[float, float, float]) -> float:
        """Time the ego needs from here to the end of its turn arc (and its rear half past it): at its
        speed capped at the turn speed, accelerating comfortably from below it (a lower bound on the
        accelerations of both worlds' egos, so the estimate errs long)."""
        cx, radius, _ = arc
        distance = max(cx - self.x, 0.0) + radius * math.pi / 2 + EGO_LENGTH_M / 2
        v0 = min(self.v, TURN_SPEED_MPS)
        ramp_s = (TURN_SPEED_MPS - v0) / ACCEL_MPS2
        ramp_m = (v0 + TURN_SPEED_MPS) / 2 * ramp_s
        if ramp_m >= distance:
            return (math.sqrt(v0 * v0 + 2 * ACCEL_MPS2 * distance) - v0) / ACCEL_MPS2
        return ramp_s + (distance - ramp_m) / TURN_SPEED_MPS

    def _choose_accel(self, agents: list[Agent]) -> float:
        v_target = self.v_des
        arc = self._arc()
        if self.phase == "arc" or (arc is not None and self.phase == "main"):
            to_arc = 0.0 if self.phase == "arc" else arc[0] - self.x
            if self.phase == "arc" or to_arc <= (self.v**2 - TURN_SPEED_MPS**2) / (2 * DECEL_MPS2) + self.v * 2 * KEYFRAME_DT_S:
                v_target = TURN_SPEED_MPS
        wanted = 0
        safety = False
        stop = self.stop_distance(agents)
        if stop is not None:
            if stop <= 0.5 and self.v < 0.1:
                return self._set_mode(0, safety=True, accel=0.0)
            if self.v < CREEP_SPEED_MPS and stop < CREEP_STOP_RANGE_M:
                return self._set_mode(-1, safety=True, accel=-DECEL_MPS2)  # no creeping up to a stop
            needed = self.v**2 / (2 * max(stop, 0.5))
            if needed >= DECEL_MPS2 * 0.8 or stop < self.v * 2 * KEYFRAME_DT_S:
                accel = DECEL_MPS2 if needed <= DECEL_MPS2 * 1.05 else min(EMERGENCY_DECEL_MPS2, needed * 1.1)
                return self._set_mode(-1, safety=True, accel=-accel)
            v_target = min(v_target, self.v)  # hold speed until braking is due
        if self.phase == "main":
            lane_y = self.y if self.lc is None else self.lc.y_to
            gap, v_lead, _ = self.lead(lane_y, agents)
            if gap is not None:
                desired = FOLLOW_GAP_BASE_M + FOLLOW_HEADWAY_S * self.v
                if gap < desired and self.v > v_lead - 0.3:
                    wanted, safety = -1, gap < CLOSE_GAP_FRACTION * desired
                elif gap < desired + FOLLOW_GAP_SLACK_M:
                    v_target = min(v_target, max(v_lead, 0.0))
        if wanted == 0:
            if self.v + ACCEL_MPS2 * KEYFRAME_DT_S <= v_target + SPEED_TOLERANCE_MPS / 2:
                wanted = 0 if self._acceleration_would_bind(agents, stop) else 1
            elif self.v - DECEL_MPS2 * KEYFRAME_DT_S >= v_target - SPEED_TOLERANCE_MPS:
                wanted = -1
        accel = {1: ACCEL_MPS2, 0: 0.0, -1: -DECEL_MPS2}
        mode = self._set_mode(wanted, safety=safety, accel=None)
        if mode == 1 and self.v + ACCEL_MPS2 * KEYFRAME_DT_S > v_target + SPEED_TOLERANCE_MPS:
            mode = self._set_mode(0, safety=True, accel=None)  # never overshoot the target a lot
        return accel[mode]

    def _acceleration_would_bind(self, agents: list[Agent], stop: float | None) -> bool:
        """Would accelerating for the minimum hold time force braking right after? (Do not
        accelerate towards a slower lead or a stop just to brake again.)"""
        horizon = MIN_MODE_HOLD_STEPS * KEYFRAME_DT_S
        v_end = self.v + ACCEL_MPS2 * horizon
        travelled = (self.v + v_end) / 2 * horizon
        braking = v_end**2 / (2 * DECEL_MPS2) + v_end * 2 * KEYFRAME_DT_S
        if stop is not None and stop - travelled < braking:
            return True
        if self.phase != "main":
            return False
        gap, v_lead, _ = self.lead(self.y if self.lc is None else self.lc.y_to, agents)
        if gap is None:
            return False
        room = gap - travelled + v_lead * horizon + v_lead**2 / (2 * LEAD_BRAKE_ASSUMED_MPS2) - STOP_MARGIN_M
        return room < braking

    def _set_mode(self, wanted: int, safety: bool, accel: float | None):
        """Apply hysteresis; returns the acceleration when `accel` is given, else the mode."""
        if wanted == -self.mode != 0 and not safety:
            wanted = 0  # accelerate <-> decelerate passes through "maintain" unless safety forbids it
        if wanted != self.mode and (safety or self.mode_hold <= 0):
            self.mode = wanted
            self.mode_hold = MIN_MODE_HOLD_STEPS
        if accel is not None:
            self.mode = wanted
            return accel
        return self.mode

    # --- integration ---------------------------------------------------------------------------
    def step(self, agents: list[Agent]) -> None:
        self._maybe_change_lane(agents)
        a = self._choose_accel(agents)
        if self.v <= 0.0 and a < 0:
            a = 0.0
        self.mode_hold -= 1
        self.lc_cooldown = max(0, self.lc_cooldown - 1)
        dist, v_new = advance(self.v, a, KEYFRAME_DT_S)
        stopped = self.v <= CRAWL_SPEED_MPS and v_new <= CRAWL_SPEED_MPS
        lane_cross = turn_mid = None
        turn_frac = 0.0
        arc = self._arc()
        if self.phase == "main":
            x_new = self.x + dist
            if self.lc is not None:
                before = self.lc.elapsed_s
                self.lc.elapsed_s += KEYFRAME_DT_S
                # the speed is along the path: the lateral move takes its share of the distance
                y_next, _ = self.lc.offset(v_new)
                x_new = self.x + math.sqrt(max(dist * dist - (y_next - self.y) ** 2, 0.0))
                if before < LC_DURATION_S / 2 <= self.lc.elapsed_s:
                    lane_cross = (DirectionAction.CHANGE_LANE_LEFT if self.lc.y_to > self.lc.y_from
                                  else DirectionAction.CHANGE_LANE_RIGHT)
            if arc is not None and self.x <= arc[0] <= x_new:  # past the arc start already: the turn is missed
                self.phase = "arc"
                self._arc_params = arc
                self._arc_y0 = self.y
                self.arc_len = x_new - arc[0]
                self.x = arc[0]
            else:
                self.x = x_new
                if self.lc is not None:
                    self.y, self.yaw = self.lc.offset(v_new)
                    if self.lc.done:
                        self.lane, self.lc = self._lc_target, None
                        self.y, self.yaw = self.layout.forward_lane_y(self.lane), 0.0
                        self.lc_cooldown = LC_COOLDOWN_STEPS
        else:
            if self.phase == "arc":
                self.arc_len += dist
            else:
                self.cross_len += dist
        if self.phase in ("arc", "cross"):
            cx, radius, side = self._arc_params
            quarter = radius * math.pi / 2
            before = self.arc_len - dist if self.phase == "arc" else quarter + self.cross_len - dist
            if self.phase == "arc" and self.arc_len >= quarter:
                self.phase = "cross"
                self.cross_len = self.arc_len - quarter
            travelled = self.arc_len if self.phase == "arc" else quarter + self.cross_len
            if before < quarter / 2 <= travelled:
                turn_mid = DirectionAction.TURN_LEFT if side > 0 else DirectionAction.TURN_RIGHT
                turn_frac = (quarter / 2 - before) / max(dist, 1e-9)
            if self.phase == "arc":
                theta = self.arc_len / radius
                self.x = cx + radius * math.sin(theta)
                self.y = self._arc_y0 + side * radius * (1 - math.cos(theta))
                self.yaw = side * theta
            else:
                self.x = cx + radius
                self.y = self._arc_y0 + side * (radius + self.cross_len)
                self.yaw = side * math.pi / 2
        self.log.append(StepLog(a, v_new - self.v, stopped, lane_cross, turn_mid, turn_frac))
        self.v = v_new
        self.poses.append((self.x, self.y, self.yaw))
