"""The synthetic world's lane map in the nuScenes map-expansion format (v1.3), as the devkit's
`NuScenesMap(dataroot, map_name)` loads it from `<dataroot>/maps/expansion/<map_name>.json`.

What is written (the devkit's layer names and fields): every lane and lane connector with a polygon
(its nodes), from / to edge lines, a centre line as `arcline_path_3` records (straight pieces as
"LSL" with zero-length arcs, turns as quarter circles "LSL" / "RSR" of the ego's turn radius, so the
map's turn is the path the ego drives), and `connectivity` (incoming / outgoing). A road with an
intersection is cut there: each forward lane ends where its turn arc (or the box) starts, a straight
connector crosses the box, a turn connector (the lane's painted arrow) joins the crossing road.
Adjacent lanes of one direction are not linked: like the real maps, neighbours follow from the
geometry (`occvla.data.lane_map`). The drivable area is the roads as one polygon with rounded kerbs at
the intersection (`occvla.sim.drivable_area`, the simulator truth's own); the other layers are written empty.

Each scene's layout sits at its own place in the map (`nuscenes_tables.scene_origin`), since all
synthetic scenes share one location, as many real scenes share one of nuScenes' four maps.
"""

from __future__ import annotations

import math

from occvla.sim import nuscenes_tables as nt
from occvla.sim.drivable_area import drivable_area
from occvla.sim.ego import LEFT_TURN_MIN_RADIUS_M, RIGHT_TURN_RADIUS_M
from occvla.sim.world import CROSS_ROAD_HALF_LENGTH_M, LANE_WIDTH_M, Layout, Turn

MAP_VERSION = "1.3"  # the oldest version the devkit loads
# A straight piece is an arcline path of shape LSL with zero-length arcs; the devkit divides by the
# radius whatever the lengths, so it must not be 0.
STRAIGHT_RADIUS_M = 999.0
EMPTY_LAYERS = ("road_segment", "road_block", "ped_crossing", "walkway", "stop_line", "carpark_area",
                "road_divider", "lane_divider", "traffic_light")
ARC_POLYGON_POINTS = 9  # points per side of a turn connector's polygon


class _MapBuilder:
    def __init__(self, seed: int, scene: str, origin: tuple[float, float]):
        self.seed, self.scene, (self.ox, self.oy) = seed, scene, origin
        self.layers: dict[str, list] = {k: [] for k in ("node", "line", "polygon", "lane", "lane_connector",
                                                        "drivable_area")}
        self.arclines: dict[str, list[dict]] = {}
        self.outgoing: dict[str, list[str]] = {}

    def token(self, *parts) -> str:
        return nt.make_token(self.seed, self.scene, "map", *parts)

    def node(self, x: float, y: float) -> str:
        tok = self.token("node", len(self.layers["node"]))
        self.layers["node"].append({"token": tok, "x": nt.table_float(x + self.ox), "y": nt.table_float(y + self.oy)})
        return tok

    def polygon(self, points: list[tuple[float, float]]) -> str:
        tok = self.token("polygon", len(self.layers["polygon"]))
        self.layers["polygon"].append({"token": tok, "exterior_node_tokens": [self.node(x, y) for x, y in points],
                                       "holes": []})
        return tok

    def line(self, points: list[tuple[float, float]]) -> str:
        tok = self.token("line", len(self.layers["line"]))
        self.layers["line"].append({"token": tok, "node_tokens": [self.node(x, y) for x, y in points]})
        return tok

    def add(self, name: str, start: tuple[float, float, float], turn: float = 0.0, length: float = 0.0,
            radius: float = 0.0, connector: bool = False) -> str:
        """A lane (or connector) from pose `start` (local x, y, yaw): straight for `length` metres, or
        a quarter circle of `radius` to the left (turn > 0) or right (turn < 0)."""
        tok = self.token(name)
        x, y, yaw = start
        half = LANE_WIDTH_M / 2
        if turn == 0.0:
            path = {"shape": "LSL", "radius": STRAIGHT_RADIUS_M, "segment_length": [0.0, nt.table_float(length), 0.0]}
            centre = [(x, y, yaw), (x + length * math.cos(yaw), y + length * math.sin(yaw), yaw)]
        else:
            side = math.copysign(1.0, turn)
            path = {"shape": "LSL" if side > 0 else "RSR", "radius": nt.table_float(radius),
                    "segment_length": [nt.table_float(radius * math.pi / 2), 0.0, 0.0]}
            cx, cy = x - side * radius * math.sin(yaw), y + side * radius * math.cos(yaw)  # the circle's centre
            centre = []
            for k in range(ARC_POLYGON_POINTS):
                a = yaw + side * (math.pi / 2) * k / (ARC_POLYGON_POINTS - 1)
                centre.append((cx + side * radius * math.sin(a), cy - side * radius * math.cos(a), a))
        end = centre[-1]
        path["start_pose"] = [nt.table_float(x + self.ox), nt.table_float(y + self.oy), nt.table_float(yaw)]
        path["end_pose"] = [nt.table_float(end[0] + self.ox), nt.table_float(end[1] + self.oy),
                            nt.table_float(math.remainder(end[2], 2 * math.pi))]
        self.arclines[tok] = [path]
        left = [(px - half * math.sin(a), py + half * math.cos(a)) for px, py, a in centre]
        right = [(px + half * math.sin(a), py - half * math.cos(a)) for px, py, a in centre]
        polygon = self.polygon(right + left[::-1])
        if connector:
            self.layers["lane_connector"].append({"token": tok, "polygon_token": polygon})
        else:
            self.layers["lane"].append({
                "token": tok, "polygon_token": polygon, "lane_type": "CAR",
                "from_edge_line_token": self.line([left[0], right[0]]),
                "to_edge_line_token": self.line([left[-1], right[-1]]),
                "left_lane_divider_segments": [], "right_lane_divider_segments": []})
        self.outgoing.setdefault(tok, [])
        return tok

    def connect(self, a: str, b: str) -> None:
        self.outgoing[a].append(b)


def scene_map(seed: int, scene: str, layout: Layout, origin: tuple[float, float]) -> dict:
    """The map records of one scene's layout, placed at `origin` (global x, y of the layout's 0, 0)."""
    m = _MapBuilder(seed, scene, origin)
    lay = layout
    ix = lay.intersection_x
    for lane in range(lay.n_backward):
        y = lay.backward_lane_y(lane)
        m.add(f"bwd{lane}", (lay.x_max, y, math.pi), length=lay.x_max - lay.x_min)
    if ix is None:
        for lane in range(lay.n_forward):
            m.add(f"fwd{lane}", (lay.x_min, lay.forward_lane_y(lane), 0.0), length=lay.x_max - lay.x_min)
    else:
        box_out = ix + lay.cross_half_width
        north_x, south_x = ix + 0.5 * LANE_WIDTH_M, ix - 0.5 * LANE_WIDTH_M
        turns = []  # (connector token, side, end y)
        for lane, arrow in enumerate(lay.lane_turns):
            y = lay.forward_lane_y(lane)
            if arrow == Turn.LEFT:  # the ego's arcs (ego.EgoState._arc)
                radius = max(LEFT_TURN_MIN_RADIUS_M, lay.road_left_y - y + 1.5)
                split, side = north_x - radius, 1.0
            elif arrow == Turn.RIGHT:
                radius, split, side = RIGHT_TURN_RADIUS_M, south_x - RIGHT_TURN_RADIUS_M, -1.0
            else:
                radius, split, side = 0.0, lay.intersection_entry_x(), 0.0
            before = m.add(f"fwd{lane}_in", (lay.x_min, y, 0.0), length=split - lay.x_min)
            straight = m.add(f"fwd{lane}_straight", (split, y, 0.0), length=box_out - split, connector=True)
            after = m.add(f"fwd{lane}_out", (box_out, y, 0.0), length=lay.x_max - box_out)
            m.connect(before, straight)
            m.connect(straight, after)
            if side:
                turn = m.add(f"fwd{lane}_turn_{arrow.value}", (split, y, 0.0), turn=side, radius=radius, connector=True)
                m.connect(before, turn)
                turns.append((turn, side, y + side * radius))
        far = CROSS_ROAD_HALF_LENGTH_M
        north_join = max([lay.road_left_y] + [end for _, side, end in turns if side > 0])
        south_join = min([lay.road_right_y] + [end for _, side, end in turns if side < 0])
        for name, x, d, start, join in (("crossN", north_x, 1.0, lay.road_right_y, north_join),
                                        ("crossS", south_x, -1.0, lay.road_left_y, south_join)):
            yaw = d * math.pi / 2
            into = m.add(f"{name}_in", (x, -far * d, yaw), length=far + d * start)
            through = m.add(f"{name}_through", (x, start, yaw), length=d * (join - start), connector=True)
            out = m.add(f"{name}_out", (x, join, yaw), length=far - d * join)
            m.connect(into, through)
            m.connect(through, out)
            for turn, side, _ in turns:
                if side == d:
                    m.connect(turn, out)
    road = m.polygon([(float(x), float(y)) for x, y in drivable_area(lay).exterior.coords[:-1]])
    m.layers["drivable_area"].append({"token": m.token("drivable_area"), "polygon_tokens": [road]})
    incoming: dict[str, list[str]] = {tok: [] for tok in m.outgoing}
    for a, outs in m.outgoing.items():
        for b in outs:
            incoming[b].append(a)
    return {**m.layers, "arcline_path_3": m.arclines,
            "connectivity": {tok: {"incoming": incoming[tok], "outgoing": outs} for tok, outs in m.outgoing.items()}}


def map_expansion(scene_maps: list[dict]) -> dict:
    """One map-expansion JSON from the scenes' records (scene order)."""
    out: dict = {"version": MAP_VERSION}
    for key in ("node", "line", "polygon", "lane", "lane_connector", "drivable_area"):
        out[key] = [r for s in scene_maps for r in s[key]]
    for key in EMPTY_LAYERS:
        out[key] = []
    out["arcline_path_3"] = {k: v for s in scene_maps for k, v in s["arcline_path_3"].items()}
    out["connectivity"] = {k: v for s in scene_maps for k, v in s["connectivity"].items()}
    xs = [n["x"] for n in out["node"]] or [0.0]
    ys = [n["y"] for n in out["node"]] or [0.0]
    out["canvas_edge"] = [float(math.ceil(max(xs))), float(math.ceil(max(ys)))]
    return out
