"""The logged ego of the synthetic world, scored as a plan (tracked by the bicycle model), never
collides at fault, never leaves the drivable area, never drives against the lanes' direction, keeps
its lane and obeys the light, in both world versions: the scorer's inputs (agents' futures at 10 Hz,
the drivable area, the route, the lanes, the intersection, the light's stop line) are built right."""

import numpy as np
import pytest

from occvla.drive.logged_scene import logged_history, logged_plan, scoring_scene
from occvla.metrics.epdms import score_plan_extended
from occvla.metrics.pdm_score import drivable_area_compliance, no_at_fault_collision, score_plan
from occvla.metrics.plan_tracking import track_plan
from occvla.sim.scenario import simulate_scene

SCENES, FRAMES = 6, 20


@pytest.mark.parametrize("world_version", [1, 2])
def test_the_logged_ego_scores_nc_and_dac_one_on_every_frame(world_version):
    pdms = []
    for scene in range(SCENES):
        sim = simulate_scene(3, scene, FRAMES, world_version)
        for frame in range(0, FRAMES - 6, 3):
            plan, speed = logged_plan(sim, frame)
            states = track_plan(plan, speed)
            context = scoring_scene(sim, frame)
            assert no_at_fault_collision(states, context) == 1.0, (scene, frame)
            assert drivable_area_compliance(states, context) == 1.0, (scene, frame)
            pdms.append(score_plan(states, context, expert_progress_m=0.0).pdms)
    assert len(pdms) == SCENES * 5 and np.mean(pdms) > 0.5


@pytest.mark.parametrize("world_version", [1, 2])
def test_the_logged_ego_passes_ddc_tlc_and_lane_keeping(world_version):
    with_intersection = 0
    for scene in range(SCENES):
        sim = simulate_scene(3, scene, FRAMES, world_version)
        with_intersection += sim.layout.intersection_x is not None
        for frame in range(0, FRAMES - 6, 2):
            plan, speed = logged_plan(sim, frame)
            context = scoring_scene(sim, frame)
            assert len(context.lanes) == sim.layout.n_forward + sim.layout.n_backward + 2 * (
                sim.layout.intersection_x is not None)
            scores = score_plan_extended(track_plan(plan, speed), context, 0.0, logged_history(sim, frame))
            assert (scores.ddc, scores.tlc, scores.lk) == (1.0, 1.0, 1.0), (scene, frame)
            assert (context.red_lights == ()) == (world_version == 1 or sim.controls.light is None)
    assert with_intersection >= 2  # turns and crossings were among the frames checked


def test_a_world_2_light_is_its_stop_line_with_the_recorded_state_held_between_key_frames():
    scene = next(s for s in range(20) if simulate_scene(3, s, FRAMES, 2).controls.light is not None)
    sim = simulate_scene(3, scene, FRAMES, 2)
    (light,) = scoring_scene(sim, 4).red_lights
    entry = sim.layout.intersection_entry_x()
    x, y, yaw = sim.ego_poses[4]
    assert abs(yaw) < 0.1  # on the main road, heading along global +x: the ego frame's x is along it
    x0, _, x1, _ = light.line.bounds  # in the ego frame
    assert x1 == pytest.approx(entry - x, abs=0.3) and x1 - x0 == pytest.approx(0.6, abs=0.1)
    expected = [sim.light_states[4 + k // 5].must_stop for k in range(31)]
    assert light.holds_T.tolist() == expected


def test_the_history_ends_at_the_current_pose_and_is_missing_at_the_first_frame():
    sim = simulate_scene(3, 0, FRAMES, 2)
    assert logged_history(sim, 0) is None
    history = logged_history(sim, 5)
    assert len(history.t_s) == 16 and history.t_s[-1] == 0.0
    assert np.allclose(history.xy_T2[-1], 0.0, atol=1e-9) and history.speed_T[-1] == pytest.approx(sim.ego_speeds[5])


def test_a_frame_without_a_full_future_is_refused():
    sim = simulate_scene(3, 0, 10, 2)
    with pytest.raises(ValueError, match="no full 3 s future"):
        scoring_scene(sim, 4)
