"""What regulates the ego in the causal world (world version 2): speed-limit signs, a traffic light
or a stop sign at the intersection. Each is drawn (a pole and a face, `control_boxes`), so every
reason the ego has to change speed is something the cameras can show.

The light runs a fixed cycle (green, amber, red, red + amber) from a per-scene phase offset; its
state is a pure function of time, so the renderer and the driver read the same state.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from occvla.sim.world import GROUND_TOP_Z, LANE_WIDTH_M, MANMADE, StaticBox

# Speed limits (km/h) the signs show, as nuScenes' Boston and Singapore urban roads post them.
SPEED_LIMITS_KMH = (30, 40, 50)
KMH = 1.0 / 3.6
# A light's cycle, seconds; amber and red + amber as in Germany / Singapore practice.
GREEN_S_RANGE = (8.0, 14.0)
AMBER_S = 3.0
RED_S_RANGE = (6.0, 12.0)
RED_AMBER_S = 2.0
AMBER_STOP_MAX_DECEL_MPS2 = 3.0  # on amber the ego stops if this deceleration suffices, else goes
STOP_SIGN_STAND_S = 1.0  # a stop sign means standing still this long at its line
# Where the furniture stands and how big it is (a face must span a few pixels at 112 px and 30 m).
POLE_SIDE_M = 0.3
SIGN_FACE_M = 0.9
SIGN_FACE_Z = (1.6, 2.5)  # above the road surface
LIGHT_HEAD_Z = (2.6, 3.8)
LIGHT_HEAD_SIDE_M = 0.8
KERB_OFFSET_M = 0.8  # on the sidewalk, this far from the road edge


class LightState(enum.Enum):
    GREEN = "green"
    AMBER = "amber"
    RED = "red"
    RED_AMBER = "red_amber"

    @property
    def must_stop(self) -> bool:
        """Red and red + amber hold the traffic at the line (amber: see `stops_on_amber`)."""
        return self in (LightState.RED, LightState.RED_AMBER)


@dataclass(frozen=True)
class SpeedSign:
    x: float  # along the main road, on the forward lanes' kerb
    limit_kmh: int

    @property
    def limit_mps(self) -> float:
        return self.limit_kmh * KMH


@dataclass(frozen=True)
class TrafficLight:
    x: float  # the stop line it controls (the forward lanes' intersection entry)
    green_s: float
    red_s: float
    offset_s: float  # time into the cycle at t = 0

    @property
    def cycle_s(self) -> float:
        return self.green_s + AMBER_S + self.red_s + RED_AMBER_S

    def state(self, t_s: float) -> LightState:
        u = (t_s + self.offset_s) % self.cycle_s
        if u < self.green_s:
            return LightState.GREEN
        if u < self.green_s + AMBER_S:
            return LightState.AMBER
        if u < self.green_s + AMBER_S + self.red_s:
            return LightState.RED
        return LightState.RED_AMBER


@dataclass(frozen=True)
class StopSign:
    x: float  # its stop line


@dataclass(frozen=True)
class Controls:
    """The regulation of one scene's main road in the ego's direction."""

    speed_signs: tuple[SpeedSign, ...]  # sorted by x; the first stands behind the ego's start
    light: TrafficLight | None = None
    stop_sign: StopSign | None = None

    def limit_at(self, x: float) -> float:
        """The limit (m/s) in force at x: the last sign passed (the first sign's before it)."""
        limit = self.speed_signs[0].limit_mps
        for s in self.speed_signs:
            if s.x <= x:
                limit = s.limit_mps
        return limit

    def next_sign(self, x: float) -> SpeedSign | None:
        return next((s for s in self.speed_signs if s.x > x), None)


def stops_on_amber(v: float, distance_m: float) -> bool:
    """Amber: stop if a comfortable deceleration brings the car to rest before the line."""
    if distance_m <= 0.0:
        return False
    return v * v / (2.0 * distance_m) <= AMBER_STOP_MAX_DECEL_MPS2


def light_holds(light: TrafficLight, t_s: float, v: float, distance_m: float) -> bool:
    """Must a vehicle `distance_m` before the line, at speed v, stop for the light at time t?"""
    state = light.state(t_s)
    if distance_m <= 0.0:
        return False  # already over the line: clear the intersection
    if state.must_stop:
        return True
    return state == LightState.AMBER and stops_on_amber(v, distance_m)


# --- drawing ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FaceBox:
    """A sign face or a light head: a box in the global frame that the cameras draw in its own colour
    (image-only; the labels hold it as manmade voxels through `control_boxes`)."""

    cx: float
    cy: float
    z0: float
    z1: float
    side_x: float
    side_y: float
    kind: str  # "speed_<kmh>", "stop", "light"


def _post(x: float, y: float, z_top: float) -> StaticBox:
    return StaticBox(x, y, POLE_SIDE_M, POLE_SIDE_M, GROUND_TOP_Z, GROUND_TOP_Z + z_top, MANMADE)


def furniture(controls: Controls, road_right_y: float) -> tuple[tuple[StaticBox, ...], tuple[FaceBox, ...]]:
    """(poles and faces as labelled static boxes, the faces as drawn) of every sign and light.

    Everything stands on the right-hand sidewalk just beyond the kerb (right-hand traffic), facing
    the ego; a light's head also hangs over the nearest lane on a mast, where a driver looks."""
    y = road_right_y - KERB_OFFSET_M
    statics: list[StaticBox] = []
    faces: list[FaceBox] = []

    def face(x: float, fy: float, z: tuple[float, float], side: float, kind: str) -> None:
        z0, z1 = GROUND_TOP_Z + z[0], GROUND_TOP_Z + z[1]
        faces.append(FaceBox(x, fy, z0, z1, POLE_SIDE_M, side, kind))
        statics.append(StaticBox(x, fy, POLE_SIDE_M, side, z0, z1, MANMADE))

    for s in controls.speed_signs:
        statics.append(_post(s.x, y, SIGN_FACE_Z[0]))
        face(s.x, y, SIGN_FACE_Z, SIGN_FACE_M, f"speed_{s.limit_kmh}")
    if controls.stop_sign is not None:
        x = controls.stop_sign.x - 1.0
        statics.append(_post(x, y, SIGN_FACE_Z[0]))
        face(x, y, SIGN_FACE_Z, SIGN_FACE_M, "stop")
    if controls.light is not None:
        x = controls.light.x - 1.0
        statics.append(_post(x, y, LIGHT_HEAD_Z[1]))
        face(x, y, LIGHT_HEAD_Z, LIGHT_HEAD_SIDE_M, "light")
        # the mast's head over the outer forward lane
        face(x, road_right_y + LANE_WIDTH_M, (4.6, 5.6), LIGHT_HEAD_SIDE_M, "light")
        statics.append(StaticBox(x, y + (LANE_WIDTH_M + KERB_OFFSET_M) / 2, POLE_SIDE_M,
                                 LANE_WIDTH_M + KERB_OFFSET_M, GROUND_TOP_Z + 5.6, GROUND_TOP_Z + 5.9, MANMADE))
    return tuple(statics), tuple(faces)


# Image colours (RGB) of the faces: at 112 px a digit is not legible, so the posted limit is also
# coded by the face's colour (a simplification of real signs, stated in the README): a driver model
# can read "30 / 40 / 50" from a few pixels.
SPEED_FACE_RGB = {30: (245, 245, 245), 40: (250, 220, 60), 50: (60, 200, 250)}
STOP_FACE_RGB = (215, 20, 30)
LIGHT_RGB = {LightState.GREEN: (40, 240, 90), LightState.AMBER: (255, 170, 0), LightState.RED: (255, 25, 25),
             LightState.RED_AMBER: (255, 100, 10)}


def face_colour(face: FaceBox, light_state: LightState | None) -> tuple[int, int, int]:
    if face.kind == "light":
        assert light_state is not None, "a light face needs the light's state"
        return LIGHT_RGB[light_state]
    if face.kind == "stop":
        return STOP_FACE_RGB
    return SPEED_FACE_RGB[int(face.kind.split("_")[1])]

