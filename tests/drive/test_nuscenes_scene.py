"""The scoring scene built from a nuScenes dataroot's records (here a synthetic world written to disk)
agrees with the one built from the simulator's truth: the same agents within the annotated range
with the same futures, the same drivable area, the same logged plan; the logged ego scores NC = DAC
= 1 (and DDC = LK = 1) on it; a dataroot without a map expansion is refused naming the file."""

import numpy as np
import pytest
from shapely import box

from occvla.data.errors import DataFormatError
from occvla.data.nuscenes_source import open_nuscenes, scene_samples
from occvla.drive.logged_scene import logged_plan, scoring_scene
from occvla.drive.nuscenes_scene import NuScenesScenes
from occvla.metrics.epdms import score_plan_extended
from occvla.metrics.plan_tracking import track_plan
from occvla.sim.scenario import simulate_scene
from occvla.sim.synth_scene import ANNOTATION_RANGE_M

from .conftest import TINY_WORLD


def _frames(world):
    """(NuScenesScenes, [(scene index, key frame, sample token)]) of every frame with a full future."""
    nusc = open_nuscenes(world / "nuscenes", "v1.0-synth")
    frames = []
    for record in nusc.scene:
        samples = scene_samples(nusc, record)
        index = int(record["name"].rsplit("-", 1)[1])
        frames += [(index, k, s["token"]) for k, s in enumerate(samples[:-6])]
    return NuScenesScenes(nusc, world / "nuscenes"), frames


def test_the_logged_ego_scores_nc_dac_ddc_lk_one_on_the_nuscenes_scenes(tiny_world):
    scenes, frames = _frames(tiny_world)
    assert len(frames) == 2 * (TINY_WORLD["frames_per_scene"] - 6)
    for _, k, token in frames:
        frame = scenes.frame(token)
        assert frame.frame_index == k and (frame.history is None) == (k == 0)
        scores = score_plan_extended(track_plan(frame.plan_T2, frame.speed_mps), frame.scene, 0.0, frame.history)
        assert (scores.nc, scores.dac, scores.ddc, scores.tlc, scores.lk) == (1.0,) * 5, (frame.scene_name, k)
        assert frame.scene.red_lights == () and frame.scene.speed_limit_mps is None


def test_the_nuscenes_scene_agrees_with_the_truth_scene(tiny_world):
    scenes, frames = _frames(tiny_world)
    sims = {i: simulate_scene(TINY_WORLD["seed"], i, TINY_WORLD["frames_per_scene"]) for i in {f[0] for f in frames}}
    window = box(-60.0, -60.0, 60.0, 60.0)
    future_gaps_m = []
    for index, k, token in frames:
        frame, truth = scenes.frame(token), scoring_scene(sims[index], k)
        annotated = [a for a in truth.agents if np.abs(a.xy_T2[0]).max() <= ANNOTATION_RANGE_M]
        assert len(frame.scene.agents) == len(annotated) > 5, (index, k)
        for agent in frame.scene.agents:
            twin = min(annotated, key=lambda a: np.linalg.norm(a.xy_T2[0] - agent.xy_T2[0]))
            assert np.linalg.norm(twin.xy_T2[0] - agent.xy_T2[0]) < 1e-3
            assert (twin.length, twin.width, twin.dynamic) == (agent.length, agent.width, agent.dynamic)
            future_gaps_m.append(np.linalg.norm(twin.xy_T2 - agent.xy_T2, axis=1))
        assert frame.scene.drivable.intersection(window).symmetric_difference(truth.drivable.intersection(window)).area < 1.0
        plan, speed = logged_plan(sims[index], k)
        assert np.abs(frame.plan_T2 - plan).max() < 1e-3 and frame.speed_mps == pytest.approx(speed, abs=0.6)
        assert len(frame.scene.lanes) >= len(truth.lanes)  # the map cuts each lane at the junction
    # an agent annotated over the whole horizon agrees to the tables' rounding; one that leaves the
    # annotated range goes on at its last velocity, which the truth's agent changes a little in 0.5 s
    gaps = np.array(future_gaps_m)
    assert (gaps.max(axis=1) < 0.05).mean() > 0.9 and gaps[:, :6].max() < 0.15


def test_a_dataroot_without_a_map_expansion_is_refused_naming_the_file(tiny_world, tmp_path):
    nusc = open_nuscenes(tiny_world / "nuscenes", "v1.0-synth")
    token = scene_samples(nusc, nusc.scene[0])[0]["token"]
    with pytest.raises(DataFormatError, match=r"maps/expansion/boston-seaport.json: no map expansion"):
        NuScenesScenes(nusc, tmp_path).frame(token)


def test_a_key_frame_without_a_full_future_is_refused(tiny_world):
    scenes, _ = _frames(tiny_world)
    last = scene_samples(scenes.nusc, scenes.nusc.scene[0])[-3]["token"]
    with pytest.raises(ValueError, match="no full 3 s future"):
        scenes.frame(last)


def test_a_map_location_that_is_not_a_safe_name_is_refused_before_any_file_is_read(tiny_world, tmp_path):
    # log.json's location names the map expansion file (maps/expansion/<location>.json): "../x" would
    # read outside the dataroot, in the scene builder and in prepare's lane graph alike
    from occvla.data.lane_map import LaneGraph

    nusc = open_nuscenes(tiny_world / "nuscenes", "v1.0-synth")
    token = scene_samples(nusc, nusc.scene[0])[0]["token"]
    nusc.get("log", nusc.scene[0]["log_token"])["location"] = "../../outside"
    with pytest.raises(DataFormatError, match=r"log\.json: log .* field 'location': '../../outside' is not a safe name"):
        NuScenesScenes(nusc, tiny_world / "nuscenes").frame(token)
    with pytest.raises(DataFormatError, match=r"log\.json field 'location': '../../outside' is not a safe name"):
        LaneGraph.load(tiny_world / "nuscenes", "../../outside")
