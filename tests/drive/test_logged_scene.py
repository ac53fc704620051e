"""The logged ego of the synthetic world, scored as a plan (tracked by the bicycle model), never
collides at fault and never leaves the drivable area, in both world versions: the scorer's inputs
(agents' futures at 10 Hz, the drivable area, the route) are built right."""

import numpy as np
import pytest

from occvla.drive.logged_scene import logged_plan, scoring_scene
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


def test_a_frame_without_a_full_future_is_refused():
    sim = simulate_scene(3, 0, 10, 2)
    with pytest.raises(ValueError, match="no full 3 s future"):
        scoring_scene(sim, 4)
