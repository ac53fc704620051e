"""Direction labels from the HD map: the synthetic world's map expansion loads in the devkit's
NuScenesMap, `prepare` labels from it (summary.json counts the map-matched frames), and its
agreement with the world's true intent is no worse than the trajectory rule's."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from occvla.core.meta_action import DirectionAction
from occvla.data.devkit import NuScenesMap
from occvla.data.lane_map import MAP_EXPANSION_DIR, SOURCE_MAP, SOURCE_NO_LANE, LaneGraph
from occvla.sim import hd_map
from occvla.sim import nuscenes_tables as nt
from occvla.sim.synth import SynthConfig, synthesize
from occvla.sim.world import Layout, Turn

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from labeller_map_agreement import measure  # noqa: E402

# Seed 7: scene 0 changes lane left (frames 0-2), then turns left at its intersection (10-14).
SCENES, FRAMES, SEED = 2, 20, 7
# The map rule may lose at most this share of frames (at least one: the world is small) against the
# trajectory rule; both get every frame of it right today.
TOLERANCE = 0.03


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lane_map") / "world"
    synthesize(SynthConfig(out=out, scenes=SCENES, frames_per_scene=FRAMES, image_size=32, seed=SEED, workers=1),
               progress=False)
    return out


def test_the_synthetic_map_expansion_loads_in_the_devkit_with_a_lane_graph(world):
    nusc_map = NuScenesMap(str(world / "nuscenes"), nt.LOCATION)
    assert nusc_map.lane and nusc_map.lane_connector
    graph = LaneGraph(nusc_map)
    turns = {lane.turn for lane in graph.lanes if lane.turn is not None}
    assert DirectionAction.TURN_LEFT in turns
    # the first scene's ego starts in a forward lane at its origin, heading +x
    x0, y0 = nt.scene_origin(0)
    start = graph.match(np.array([x0, y0 - 1.75]), 0.0)
    assert start is not None and graph.lanes[start.lane].turn is None
    assert graph.match(np.array([x0, y0 - 1.75]), np.pi) is None  # no lane runs the other way there


def test_prepare_labels_from_the_map_and_agrees_with_true_intent_at_least_as_well(world, tmp_path):
    result = measure(world, tmp_path)
    sources = result["map"]["sources"]
    n = sum(result["map"]["totals"].values())
    assert n == sum(result["trajectory"]["totals"].values()) >= 2 * (FRAMES - 6)
    assert sources[SOURCE_MAP] >= 0.9 * n, sources  # the ego drives on mapped lanes
    assert result["trajectory"]["sources"] == {"trajectory_no_map": n}
    assert {"turn left", "change lane left"} <= set(result["map"]["totals"])
    map_hits, trajectory_hits = (sum(result[r]["hits"].values()) for r in ("map", "trajectory"))
    assert map_hits >= trajectory_hits - max(1, TOLERANCE * n), result


# A hand-made layout: 2 forward lanes (y = -1.75 with a left-turn arrow, y = -5.25 straight), one
# backward lane, an intersection at x = 100; its map placed at ORIGIN.
ORIGIN = (1000.0, 2000.0)
HAND_LAYOUT = Layout(n_forward=2, n_backward=1, intersection_x=100.0, crosswalk_x=60.0,
                     lane_turns=(Turn.LEFT, Turn.STRAIGHT), x_min=-60.0, x_max=300.0, structures=(), gravel_blocks=())


@pytest.fixture(scope="module")
def hand_graph(tmp_path_factory) -> LaneGraph:
    root = tmp_path_factory.mktemp("hand_map")
    (root / MAP_EXPANSION_DIR).mkdir(parents=True)
    content = hd_map.map_expansion([hd_map.scene_map(0, "hand", HAND_LAYOUT, ORIGIN)])
    (root / MAP_EXPANSION_DIR / f"{nt.LOCATION}.json").write_text(json.dumps(content))
    return LaneGraph.load(root, nt.LOCATION)


def _poses(local_xy_yaw) -> np.ndarray:
    return np.array([(x + ORIGIN[0], y + ORIGIN[1], yaw) for x, y, yaw in local_xy_yaw])


def test_hand_made_trajectories_get_the_lane_graphs_direction(hand_graph):
    straight = [(x, -5.25, 0.0) for x in range(0, 43, 7)]
    assert hand_graph.direction(_poses(straight)) == (DirectionAction.GO_STRAIGHT, SOURCE_MAP)
    # through the intersection on the straight connector, lane -> connector -> lane
    through = [(x, -5.25, 0.0) for x in range(80, 123, 7)]
    assert hand_graph.direction(_poses(through)) == (DirectionAction.GO_STRAIGHT, SOURCE_MAP)
    # a cosine lane change from y = -1.75 to -5.25 over 42 m: into the lane on the right
    change = []
    for x in range(0, 43, 7):
        u = x / 42
        change.append((x, -1.75 - 3.5 * (1 - math.cos(math.pi * u)) / 2,
                       math.atan(-3.5 * math.pi / 2 / 42 * math.sin(math.pi * u))))
    assert hand_graph.direction(_poses(change)) == (DirectionAction.CHANGE_LANE_RIGHT, SOURCE_MAP)
    # the same move mirrored (from y = -5.25 to -1.75): into the lane on the left
    mirrored = [(x, -7.0 - y, -yaw) for x, y, yaw in change]
    assert hand_graph.direction(_poses(mirrored)) == (DirectionAction.CHANGE_LANE_LEFT, SOURCE_MAP)
    # the left-turn arrow's arc (radius 9.25 m from x = 92.5): its midpoint is passed
    radius, x0 = 9.25, 92.5
    turn = [(80.0, -1.75, 0.0), (86.0, -1.75, 0.0)] + [
        (x0 + radius * math.sin(t), -1.75 + radius * (1 - math.cos(t)), t) for t in (0.0, 0.4, 0.8, 1.2, math.pi / 2)]
    assert hand_graph.direction(_poses(turn)) == (DirectionAction.TURN_LEFT, SOURCE_MAP)
    # stopping short of the arc's midpoint is no turn
    assert hand_graph.direction(_poses(turn[:5])) == (DirectionAction.GO_STRAIGHT, SOURCE_MAP)


def test_poses_off_the_lanes_or_against_them_match_no_lane(hand_graph):
    off_road = [(x, 50.0, 0.0) for x in range(0, 43, 7)]
    assert hand_graph.direction(_poses(off_road)) == (None, SOURCE_NO_LANE)
    wrong_way = [(x, -1.75, math.pi) for x in range(42, -1, -7)]
    assert hand_graph.direction(_poses(wrong_way)) == (None, SOURCE_NO_LANE)
