"""Other road users: their classes, sizes and motion (IDM car-following on lanes, pedestrians on
sidewalks and crosswalks, parked and static objects).

Motion is integrated at the key-frame step (0.5 s) with constant acceleration inside a step, so
every agent's annotated box at a key frame is its exact state.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from occvla.constants import OCC_CLASS_NAMES


@dataclass(frozen=True)
class AgentClass:
    category: str  # real nuScenes category name
    occ_class: int  # Occ3D class id
    size_wlh: tuple[float, float, float]  # metres, nuScenes order (width, length, height)
    qa_name: str  # NuScenes-QA object word


def _occ(name: str) -> int:
    return OCC_CLASS_NAMES.index(name)


CAR = AgentClass("vehicle.car", _occ("car"), (1.9, 4.6, 1.7), "car")
TRUCK = AgentClass("vehicle.truck", _occ("truck"), (2.5, 7.5, 3.0), "truck")
BUS = AgentClass("vehicle.bus.rigid", _occ("bus"), (2.9, 11.0, 3.4), "bus")
MOTORCYCLE = AgentClass("vehicle.motorcycle", _occ("motorcycle"), (0.8, 2.1, 1.5), "motorcycle")
BICYCLE = AgentClass("vehicle.bicycle", _occ("bicycle"), (0.6, 1.7, 1.3), "bicycle")
PEDESTRIAN = AgentClass("human.pedestrian.adult", _occ("pedestrian"), (0.7, 0.7, 1.75), "pedestrian")
BARRIER = AgentClass("movable_object.barrier", _occ("barrier"), (2.2, 0.6, 1.0), "barrier")
CONE = AgentClass("movable_object.trafficcone", _occ("traffic_cone"), (0.4, 0.4, 0.8), "traffic cone")
ALL_CLASSES: tuple[AgentClass, ...] = (CAR, TRUCK, BUS, MOTORCYCLE, BICYCLE, PEDESTRIAN, BARRIER, CONE)


class Motion(enum.Enum):
    LANE = "lane"  # follows a lane with IDM (vehicles, riders)
    PARKED = "parked"  # never moves
    SIDEWALK = "sidewalk"  # pedestrian walking or standing along a sidewalk
    CROSSING = "crossing"  # pedestrian that crosses the main road at the crosswalk when triggered


# IDM parameters (Treiber et al.): why these: typical urban values.
IDM_ACCEL = 1.2
IDM_DECEL = 2.0
IDM_MIN_GAP_M = 2.5
IDM_HEADWAY_S = 1.4
IDM_MAX_DECEL = 6.0
MOVING_SPEED_MPS = 0.3  # below this a vehicle is "stopped" (nuScenes attribute)
PED_MOVING_SPEED_MPS = 0.2
PED_YIELD_DISTANCE_M = 25.0  # a pedestrian does not step out in front of a car this close


@dataclass
class Agent:
    cls: AgentClass
    motion: Motion
    x: float
    y: float
    yaw: float
    v: float = 0.0
    v_des: float = 0.0
    # LANE: axis 0 drives along x (main road), 1 along y (crossing road); direction +-1.
    axis: int = 0
    direction: float = 1.0
    stop_at: float | None = None  # along-road coordinate of a stop line this agent must not pass
    ridden: bool = True  # cycles: with rider
    parked: bool = False  # vehicles that never move are "parked"; blockers are "stopped"
    # CROSSING: trigger distance of the ego to the crosswalk, start / end y
    trigger_m: float = 0.0
    cross_to_y: float = 0.0
    started: bool = False
    walk_block: tuple[float, float] | None = None  # SIDEWALK: x range a walker never enters
    limit_factor: float | None = None  # world version 2: v_des = this x the posted limit where it drives
    history: list[tuple[float, float, float, float]] = field(default_factory=list)  # (x, y, yaw, v) per frame

    @property
    def length(self) -> float:
        return self.cls.size_wlh[1]

    def along(self) -> float:
        return self.x if self.axis == 0 else self.y

    def lateral(self) -> float:
        return self.y if self.axis == 0 else self.x

    def attribute(self, speed: float | None = None) -> str:
        """The nuScenes attribute name at `speed` (default: the current speed)."""
        v = self.v if speed is None else speed
        cat = self.cls.category
        if cat.startswith("human.pedestrian"):
            return "pedestrian.moving" if v > PED_MOVING_SPEED_MPS else "pedestrian.standing"
        if cat in (BICYCLE.category, MOTORCYCLE.category):
            return "cycle.with_rider" if self.ridden else "cycle.without_rider"
        if cat.startswith("vehicle"):
            if self.parked:
                return "vehicle.parked"
            return "vehicle.moving" if v > MOVING_SPEED_MPS else "vehicle.stopped"
        return ""  # movable objects carry no attribute in nuScenes

    def record(self) -> None:
        self.history.append((self.x, self.y, self.yaw, self.v))


def idm_acceleration(v: float, v_des: float, gap: float | None, v_lead: float) -> float:
    """Intelligent Driver Model; gap is bumper-to-bumper (None: free road)."""
    free = 1.0 - (v / max(v_des, 0.1)) ** 4
    if gap is None:
        return IDM_ACCEL * free
    s_star = IDM_MIN_GAP_M + max(0.0, v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * math.sqrt(IDM_ACCEL * IDM_DECEL)))
    return max(-IDM_MAX_DECEL, IDM_ACCEL * (free - (s_star / max(gap, 0.1)) ** 2))


def advance(v: float, a: float, dt: float) -> tuple[float, float]:
    """Distance and end speed over dt with constant acceleration, never reversing."""
    v_end = v + a * dt
    if v_end >= 0:
        return v * dt + 0.5 * a * dt * dt, v_end
    return v * v / (2 * -a), 0.0


def lane_leader(agent: Agent, agents: list[Agent], extra: list[tuple[float, float, float, float]],
                arrays: AgentArrays | None = None) -> tuple[float | None, float]:
    """(gap, leader speed) of the nearest obstacle ahead in the agent's lane.

    `extra` holds obstacles that are not agents (the ego) as (axis-0 x, y, length, speed); `arrays`,
    when given, is the agents' current state as arrays (the same search, vectorised).
    """
    best_gap, best_v = (None, 0.0) if arrays is None else arrays.leader(agent)
    s0, lat0 = agent.along(), agent.lateral()
    half = agent.length / 2

    def consider(s: float, lat: float, length: float, speed: float) -> None:
        nonlocal best_gap, best_v
        if abs(lat - lat0) > LANE_HALF_CORRIDOR_M:
            return
        ahead = (s - s0) * agent.direction
        if ahead <= 0:
            return
        gap = ahead - half - length / 2
        if best_gap is None or gap < best_gap:
            best_gap, best_v = gap, speed

    for other in agents if arrays is None else ():
        if other is agent or other.motion == Motion.SIDEWALK:
            continue
        if other.motion == Motion.LANE and (other.axis != agent.axis or other.direction != agent.direction):
            continue  # opposing or crossing traffic is never a leader
        s = other.x if agent.axis == 0 else other.y
        lat = other.y if agent.axis == 0 else other.x
        consider(s, lat, other.length, other.v)
    if agent.axis == 0:
        for ex, ey, el, ev in extra:
            consider(ex, ey, el, ev)
    if agent.stop_at is not None:
        ahead = (agent.stop_at - s0) * agent.direction
        if ahead > 0:
            gap = ahead - half
            if best_gap is None or gap < best_gap:
                best_gap, best_v = gap, 0.0
    return best_gap, best_v


LANE_HALF_CORRIDOR_M = 1.6  # obstacles within this lateral distance of a lane centre block it


_MOTION_CODES = {m: k for k, m in enumerate(Motion)}


class AgentArrays:
    """The agents' positions as arrays, kept current while a step updates them one by one, so that
    `lane_leader`'s search over all agents is one vectorised pass (the loop is O(agents^2) per step
    and dominated a long scene's simulation). Same arithmetic, same order of ties: same results."""

    def __init__(self, agents: list[Agent]) -> None:
        self.agents = agents
        self.index = {id(a): k for k, a in enumerate(agents)}
        self.motion = np.array([_MOTION_CODES[a.motion] for a in agents], dtype=np.int64)
        self.axis = np.array([a.axis for a in agents], dtype=np.int64)
        self.direction = np.array([a.direction for a in agents], dtype=np.float64)
        self.length = np.array([a.length for a in agents], dtype=np.float64)
        self.x = np.array([a.x for a in agents], dtype=np.float64)
        self.y = np.array([a.y for a in agents], dtype=np.float64)
        self.v = np.array([a.v for a in agents], dtype=np.float64)
        self._candidates: dict[tuple[int, float], np.ndarray] = {}

    def update(self, agent: Agent) -> None:
        k = self.index[id(agent)]
        self.x[k], self.y[k], self.v[k] = agent.x, agent.y, agent.v

    def leader(self, agent: Agent) -> tuple[float | None, float]:
        """(gap, speed) of the nearest other agent ahead in `agent`'s lane (lane_leader's agent loop)."""
        key = (agent.axis, agent.direction)
        if key not in self._candidates:  # who can lead an agent of this axis and direction
            lane_code = _MOTION_CODES[Motion.LANE]
            ok = self.motion != _MOTION_CODES[Motion.SIDEWALK]
            ok &= ~((self.motion == lane_code) & ((self.axis != agent.axis) | (self.direction != agent.direction)))
            self._candidates[key] = ok
        s, lat = (self.x, self.y) if agent.axis == 0 else (self.y, self.x)
        ahead = (s - agent.along()) * agent.direction
        ok = self._candidates[key] & (np.abs(lat - agent.lateral()) <= LANE_HALF_CORRIDOR_M) & (ahead > 0)
        ok[self.index[id(agent)]] = False
        gap = np.where(ok, ahead - agent.length / 2 - self.length / 2, np.inf)
        best = int(np.argmin(gap))
        if not ok[best]:
            return None, 0.0
        return float(gap[best]), float(self.v[best])


def step_agent(agent: Agent, agents: list[Agent], extra, dt: float, ego_to_crosswalk_m: float,
               arrays: AgentArrays | None = None) -> None:
    if arrays is None:
        _step_agent(agent, agents, extra, dt, ego_to_crosswalk_m, None)
    else:
        _step_agent(agent, agents, extra, dt, ego_to_crosswalk_m, arrays)
        arrays.update(agent)


def _step_agent(agent: Agent, agents: list[Agent], extra, dt: float, ego_to_crosswalk_m: float,
                arrays: AgentArrays | None) -> None:
    if agent.motion == Motion.PARKED:
        return
    if agent.motion == Motion.LANE:
        gap, v_lead = lane_leader(agent, agents, extra, arrays)
        a = idm_acceleration(agent.v, agent.v_des, gap, v_lead)
        dist, agent.v = advance(agent.v, a, dt)
        if agent.axis == 0:
            agent.x += dist * agent.direction
        else:
            agent.y += dist * agent.direction
        return
    if agent.motion == Motion.SIDEWALK:
        x_new = agent.x + agent.v * math.cos(agent.yaw) * dt
        if agent.walk_block is not None and agent.walk_block[0] - 1.0 <= x_new <= agent.walk_block[1] + 1.0:
            agent.yaw = math.pi - agent.yaw  # walkers turn back at the crossing road instead of walking onto it
            return
        agent.x = x_new
        agent.y += agent.v * math.sin(agent.yaw) * dt
        return
    # crossing pedestrian
    if not agent.started and PED_YIELD_DISTANCE_M < ego_to_crosswalk_m <= agent.trigger_m:
        agent.started = True
        agent.v = agent.v_des
    if agent.started:
        dy = agent.cross_to_y - agent.y
        step = min(abs(dy), agent.v * dt)
        agent.y += math.copysign(step, dy)
        if abs(agent.cross_to_y - agent.y) < 1e-6:
            agent.v = 0.0
            agent.started = False
            agent.trigger_m = -1.0  # crossed once; now waits on the far sidewalk


def spawn_positions(rng: np.random.Generator, lo: float, hi: float, count: int, min_spacing: float) -> list[float]:
    """`count` sorted positions in [lo, hi] at least `min_spacing` apart (fewer if they do not fit)."""
    out: list[float] = []
    for _ in range(count * 4):
        if len(out) >= count:
            break
        s = float(rng.uniform(lo, hi))
        if all(abs(s - o) >= min_spacing for o in out):
            out.append(s)
    return sorted(out)
