"""The static layout of one synthetic scene: roads, lanes, an optional 4-way intersection, a
crosswalk, sidewalks, terrain, buildings and trees, in the global frame (metres, z up).

The main road runs along global +x through y = 0; forward lanes (the ego's direction) lie on the
right (y < 0, right-hand traffic), backward lanes on the left. An intersection crosses it with a
road along y at x = `intersection_x`. Ground classes and lane markings are analytic functions of
(x, y), so voxelisation and the renderer sample them at whatever points they need.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from occvla.constants import OCC_CLASS_NAMES

DRIVEABLE = OCC_CLASS_NAMES.index("driveable_surface")
OTHER_FLAT = OCC_CLASS_NAMES.index("other_flat")
SIDEWALK = OCC_CLASS_NAMES.index("sidewalk")
TERRAIN = OCC_CLASS_NAMES.index("terrain")
MANMADE = OCC_CLASS_NAMES.index("manmade")
VEGETATION = OCC_CLASS_NAMES.index("vegetation")

LANE_WIDTH_M = 3.5  # a typical urban lane
SHOULDER_WIDTH_M = 2.5  # parking strip beside the outer lanes (driveable)
SIDEWALK_WIDTH_M = 3.0
VERGE_WIDTH_M = 4.0  # terrain / gravel strip between sidewalk and buildings, where trees stand
CROSS_LANES_PER_SIDE = 1
CROSSWALK_HALF_WIDTH_M = 2.0
# Global z of the road surface: Occ3D labels put the ground in the lowest layer (z in [-1, -0.6])
# of the ego-centred grid, with the ego frame's origin at z = 0.
GROUND_TOP_Z = -0.6
SIDEWALK_TOP_Z = -0.2  # raised one voxel, as in the real Occ3D sample (sidewalk in layers 0-1)

# Painted markings (images only; they are driveable_surface in the labels).
MARK_NONE, MARK_WHITE, MARK_YELLOW = 0, 1, 2
LINE_HALF_WIDTH_M = 0.12
DASH_PERIOD_M, DASH_ON_M = 6.0, 3.0
STOP_LINE_DEPTH_M = 0.6
ARROW_ZONE_START_M = 32.0  # arrows painted this far before the intersection box ...
ARROW_REPEAT_M = 14.0  # ... and again this much closer, so one is in view
ARROW_LENGTH_M = 6.0


class Turn(enum.Enum):
    STRAIGHT = "straight"
    LEFT = "left"
    RIGHT = "right"
    NONE = "none"


@dataclass(frozen=True)
class StaticBox:
    """An axis-aligned static structure (building, tree, hedge) in the global frame."""

    cx: float
    cy: float
    length_x: float
    width_y: float
    z0: float
    z1: float
    cls: int


@dataclass(frozen=True)
class Layout:
    n_forward: int  # lanes in the ego's direction (y < 0)
    n_backward: int
    intersection_x: float | None  # centre of the crossing road, or None
    crosswalk_x: float  # centre of a zebra crossing of the main road
    lane_turns: tuple[Turn, ...]  # painted arrow of each forward lane (index 0 = next to the centre line)
    x_min: float
    x_max: float
    structures: tuple[StaticBox, ...]
    gravel_blocks: tuple[tuple[float, float], ...]  # x ranges of the verge paved as other_flat

    # --- geometry helpers ------------------------------------------------------------------------
    @property
    def road_right_y(self) -> float:
        return -(self.n_forward * LANE_WIDTH_M + SHOULDER_WIDTH_M)

    @property
    def road_left_y(self) -> float:
        return self.n_backward * LANE_WIDTH_M + SHOULDER_WIDTH_M

    @property
    def cross_half_width(self) -> float:
        return CROSS_LANES_PER_SIDE * LANE_WIDTH_M

    def forward_lane_y(self, lane: int) -> float:
        return -(lane + 0.5) * LANE_WIDTH_M

    def backward_lane_y(self, lane: int) -> float:
        return (lane + 0.5) * LANE_WIDTH_M

    def intersection_entry_x(self) -> float:
        """x where the forward lanes enter the intersection box (the stop line)."""
        assert self.intersection_x is not None
        return self.intersection_x - self.cross_half_width

    # --- ground --------------------------------------------------------------------------------
    def ground_class(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """uint8 class of the ground surface at global (x, y)."""
        on_main = (y >= self.road_right_y) & (y <= self.road_left_y)
        walk_main = (y >= self.road_right_y - SIDEWALK_WIDTH_M) & (y <= self.road_left_y + SIDEWALK_WIDTH_M)
        cls = np.full(np.shape(x), TERRAIN, dtype=np.uint8)
        for x0, x1 in self.gravel_blocks:
            cls[(x >= x0) & (x < x1)] = OTHER_FLAT
        if self.intersection_x is not None:
            dx = np.abs(x - self.intersection_x)
            on_cross = dx <= self.cross_half_width
            walk_cross = dx <= self.cross_half_width + SIDEWALK_WIDTH_M
            cls[walk_main | walk_cross] = SIDEWALK
            cls[on_main | on_cross] = DRIVEABLE
        else:
            cls[walk_main] = SIDEWALK
            cls[on_main] = DRIVEABLE
        return cls

    def marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """uint8 paint colour (MARK_*) at global (x, y) on the road surface."""
        mark = np.zeros(np.shape(x), dtype=np.uint8)
        in_box = np.zeros(np.shape(x), dtype=bool)
        if self.intersection_x is not None:
            in_box = np.abs(x - self.intersection_x) <= self.cross_half_width
        along = ~in_box
        dashed = np.mod(x, DASH_PERIOD_M) < DASH_ON_M
        # centre line: double yellow
        centre = (np.abs(np.abs(y) - 0.2) < LINE_HALF_WIDTH_M) & along
        mark[centre] = MARK_YELLOW
        for k in range(1, self.n_forward):
            mark[(np.abs(y + k * LANE_WIDTH_M) < LINE_HALF_WIDTH_M) & along & dashed] = MARK_WHITE
        for k in range(1, self.n_backward):
            mark[(np.abs(y - k * LANE_WIDTH_M) < LINE_HALF_WIDTH_M) & along & dashed] = MARK_WHITE
        edge_r = -self.n_forward * LANE_WIDTH_M
        edge_l = self.n_backward * LANE_WIDTH_M
        mark[((np.abs(y - edge_r) < LINE_HALF_WIDTH_M) | (np.abs(y - edge_l) < LINE_HALF_WIDTH_M)) & along] = MARK_WHITE
        # zebra crossing: stripes along x across the carriageway
        zebra = (np.abs(x - self.crosswalk_x) < CROSSWALK_HALF_WIDTH_M) & (np.mod(y, 1.2) < 0.6)
        zebra &= (y > edge_r) & (y < edge_l)
        mark[zebra] = MARK_WHITE
        if self.intersection_x is not None:
            self._paint_intersection(x, y, mark)
        return mark

    def _paint_intersection(self, x: np.ndarray, y: np.ndarray, mark: np.ndarray) -> None:
        entry = self.intersection_entry_x()
        stop = (x > entry - STOP_LINE_DEPTH_M) & (x <= entry) & (y < 0) & (y > -self.n_forward * LANE_WIDTH_M)
        mark[stop] = MARK_WHITE
        for lane, turn in enumerate(self.lane_turns):
            v = y - self.forward_lane_y(lane)  # + is left of the lane centre
            for start in (entry - ARROW_ZONE_START_M, entry - ARROW_ZONE_START_M + ARROW_REPEAT_M):
                u = x - start  # 0 at the arrow's tail, + forward
                mark[_arrow(u, v, turn)] = MARK_WHITE

    # --- lanes (the "map") ---------------------------------------------------------------------
    def lanes(self) -> list[dict]:
        """Lane centrelines in the global frame (synth_lanes.json); turns are the painted arrows."""
        out: list[dict] = []
        xs = [self.x_min, self.x_max]
        for lane in range(self.n_forward):
            y = self.forward_lane_y(lane)
            out.append(
                {
                    "lane_id": f"fwd{lane}",
                    "centerline_xy": [[xs[0], y], [xs[1], y]],
                    "heading_dir": [1.0, 0.0],
                    "left_neighbor": f"fwd{lane - 1}" if lane > 0 else None,
                    "right_neighbor": f"fwd{lane + 1}" if lane + 1 < self.n_forward else None,
                    "turn": self.lane_turns[lane].value,
                }
            )
        for lane in range(self.n_backward):
            y = self.backward_lane_y(lane)
            out.append(
                {
                    "lane_id": f"bwd{lane}",
                    "centerline_xy": [[xs[1], y], [xs[0], y]],
                    "heading_dir": [-1.0, 0.0],
                    "left_neighbor": f"bwd{lane - 1}" if lane > 0 else None,
                    "right_neighbor": f"bwd{lane + 1}" if lane + 1 < self.n_backward else None,
                    "turn": Turn.NONE.value,
                }
            )
        if self.intersection_x is not None:
            x0 = self.intersection_x
            far = CROSS_ROAD_HALF_LENGTH_M
            for name, x, d in (("crossN", x0 + 0.5 * LANE_WIDTH_M, 1.0), ("crossS", x0 - 0.5 * LANE_WIDTH_M, -1.0)):
                out.append(
                    {
                        "lane_id": name,
                        "centerline_xy": [[x, -far * d], [x, far * d]],
                        "heading_dir": [0.0, d],
                        "left_neighbor": None,
                        "right_neighbor": None,
                        "turn": Turn.NONE.value,
                    }
                )
        return out


CROSS_ROAD_HALF_LENGTH_M = 400.0


def _arrow(u: np.ndarray, v: np.ndarray, turn: Turn) -> np.ndarray:
    """Boolean paint of a lane arrow in lane coordinates (u forward from the tail, v left)."""
    half_stem = 0.25
    if turn == Turn.STRAIGHT:
        stem = (u >= 0) & (u < ARROW_LENGTH_M * 0.65) & (np.abs(v) < half_stem)
        hu = u - ARROW_LENGTH_M * 0.65
        head = (hu >= 0) & (hu < ARROW_LENGTH_M * 0.35) & (np.abs(v) < 0.9 * (1 - hu / (ARROW_LENGTH_M * 0.35)))
        return stem | head
    if turn in (Turn.LEFT, Turn.RIGHT):
        side = 1.0 if turn == Turn.LEFT else -1.0
        sv = v * side  # + towards the turn
        bend = ARROW_LENGTH_M * 0.6
        stem = (u >= 0) & (u < bend + half_stem) & (np.abs(v) < half_stem)
        bar = (np.abs(u - bend) < half_stem) & (sv > -half_stem) & (sv < 0.6)
        hv = sv - 0.6
        head = (hv >= 0) & (hv < 0.9) & (np.abs(u - bend) < 0.9 * (1 - hv / 0.9))
        return stem | bar | head
    return np.zeros(np.shape(u), dtype=bool)


# --- generation ------------------------------------------------------------------------------

BUILDING_SETBACK_M = 1.0
BUILDING_LENGTH_RANGE_M = (10.0, 28.0)
BUILDING_DEPTH_RANGE_M = (8.0, 16.0)
BUILDING_HEIGHT_RANGE_M = (4.0, 14.0)
BUILDING_GAP_RANGE_M = (2.0, 10.0)
TREE_SPACING_RANGE_M = (7.0, 16.0)
TREE_TRUNK_M = 0.4
TREE_CROWN_RANGE_M = (2.0, 3.2)
TREE_HEIGHT_RANGE_M = (3.5, 7.0)
TWO_FORWARD_LANES_PROB = 0.75
CROSSWALK_MIN_X_M = 60.0  # the ego starts at x = 0 and must have room to stop  # lane changes need two lanes in the ego's direction
TURN_ARROW_SETS = {
    1: ((Turn.LEFT,), (Turn.STRAIGHT,), (Turn.RIGHT,)),
    2: ((Turn.LEFT, Turn.STRAIGHT), (Turn.STRAIGHT, Turn.RIGHT), (Turn.LEFT, Turn.RIGHT)),
}


def make_layout(rng: np.random.Generator, length_m: float, with_intersection: bool, intersection_x: float) -> Layout:
    """A random layout covering x in [-margin, length_m + margin]."""
    n_forward = 2 if rng.random() < TWO_FORWARD_LANES_PROB else 1
    n_backward = int(rng.integers(1, 3))
    margin = 60.0
    x_min, x_max = -margin, length_m + margin
    inter = intersection_x if with_intersection else None
    if inter is not None:
        turns_options = TURN_ARROW_SETS[n_forward]
        lane_turns = turns_options[int(rng.integers(len(turns_options)))]
        crosswalk_x = inter - LANE_WIDTH_M * CROSS_LANES_PER_SIDE - SIDEWALK_WIDTH_M - 40.0 - float(rng.uniform(0, 30))
        if crosswalk_x < CROSSWALK_MIN_X_M:  # too close to the start to stop for: put it past the intersection
            crosswalk_x = inter + LANE_WIDTH_M * CROSS_LANES_PER_SIDE + SIDEWALK_WIDTH_M + 30.0 + float(rng.uniform(0, 30))
    else:
        lane_turns = (Turn.NONE,) * n_forward
        crosswalk_x = max(CROSSWALK_MIN_X_M, float(rng.uniform(0.3, 0.7) * length_m))
    gravel = []
    x = x_min
    while x < x_max:
        w = float(rng.uniform(15, 40))
        if rng.random() < 0.3:
            gravel.append((x, x + w))
        x += w + float(rng.uniform(20, 60))
    probe = Layout(n_forward, n_backward, inter, crosswalk_x, lane_turns, x_min, x_max, (), ())
    structures = _structures(rng, probe)
    return Layout(n_forward, n_backward, inter, crosswalk_x, lane_turns, x_min, x_max, tuple(structures), tuple(gravel))


def _structures(rng: np.random.Generator, lay: Layout) -> list[StaticBox]:
    boxes: list[StaticBox] = []
    keep_out: list[tuple[float, float]] = []  # x ranges with no buildings (crossing road corridor)
    if lay.intersection_x is not None:
        half = lay.cross_half_width + SIDEWALK_WIDTH_M + VERGE_WIDTH_M
        keep_out.append((lay.intersection_x - half, lay.intersection_x + half))
    for side in (-1.0, 1.0):
        kerb = lay.road_right_y - SIDEWALK_WIDTH_M if side < 0 else lay.road_left_y + SIDEWALK_WIDTH_M
        front = kerb + side * (VERGE_WIDTH_M + BUILDING_SETBACK_M)
        x = lay.x_min
        while x < lay.x_max:
            length = float(rng.uniform(*BUILDING_LENGTH_RANGE_M))
            depth = float(rng.uniform(*BUILDING_DEPTH_RANGE_M))
            x0, x1 = x, x + length
            if not any(x1 > a and x0 < b for a, b in keep_out):
                boxes.append(
                    StaticBox(
                        (x0 + x1) / 2, front + side * depth / 2, length, depth, GROUND_TOP_Z,
                        GROUND_TOP_Z + float(rng.uniform(*BUILDING_HEIGHT_RANGE_M)), MANMADE,
                    )
                )
            x = x1 + float(rng.uniform(*BUILDING_GAP_RANGE_M))
        # trees in the verge
        tree_y = kerb + side * VERGE_WIDTH_M / 2
        x = lay.x_min + float(rng.uniform(0, 8))
        while x < lay.x_max:
            if not any(a <= x <= b for a, b in keep_out):
                height = float(rng.uniform(*TREE_HEIGHT_RANGE_M))
                crown = float(rng.uniform(*TREE_CROWN_RANGE_M))
                top = GROUND_TOP_Z + height
                # trunk, then crown (Occ3D labels both as vegetation)
                boxes.append(StaticBox(x, tree_y, TREE_TRUNK_M, TREE_TRUNK_M, GROUND_TOP_Z, top - crown, VEGETATION))
                boxes.append(StaticBox(x, tree_y, crown, crown, top - crown, top, VEGETATION))
            x += float(rng.uniform(*TREE_SPACING_RANGE_M))
    if lay.intersection_x is not None:
        # buildings along the crossing road, behind its sidewalks
        for side_x in (-1.0, 1.0):
            face = lay.intersection_x + side_x * (lay.cross_half_width + SIDEWALK_WIDTH_M + VERGE_WIDTH_M + BUILDING_SETBACK_M)
            for side_y in (-1.0, 1.0):
                start = (lay.road_left_y if side_y > 0 else -lay.road_right_y) + SIDEWALK_WIDTH_M + VERGE_WIDTH_M
                y = start
                while y < CROSS_ROAD_HALF_LENGTH_M * 0.5:
                    length = float(rng.uniform(*BUILDING_LENGTH_RANGE_M))
                    depth = float(rng.uniform(*BUILDING_DEPTH_RANGE_M))
                    boxes.append(
                        StaticBox(face + side_x * depth / 2, side_y * (y + length / 2), depth, length, GROUND_TOP_Z,
                                  GROUND_TOP_Z + float(rng.uniform(*BUILDING_HEIGHT_RANGE_M)), MANMADE)
                    )
                    y += length + float(rng.uniform(*BUILDING_GAP_RANGE_M))
    return boxes
