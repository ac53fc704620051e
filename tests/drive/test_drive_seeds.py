"""Mean ± sd over world seeds, on hand-made per-seed summaries."""

import pytest

from occvla.drive.drive_results import Summary
from occvla.drive.drive_seeds import MeanSd, seeds_row, summarise_seeds


def summary(ds: float, neuroncap: float | None, ncap_routes: int, policy_s: float, steps: int, **infractions) -> Summary:
    return Summary("cv", 10, ds, 3.0, 90.0, 0.9, 50.0, None, None, neuroncap, ncap_routes, dict(infractions),
                   0.0, policy_s, 0.01, steps)


def test_mean_and_sd_are_over_the_seeds_and_timings_weighted_by_steps():
    by_seed = {102: summary(60.0, 1.0, 2, 0.2, 300, collision_vehicle=2), 101: summary(70.0, None, 0, 0.1, 100,
                                                                                          collision_vehicle=1,
                                                                                          red_light=1),
               103: summary(80.0, 3.0, 1, 0.1, 100)}
    s = summarise_seeds("cv", by_seed)
    assert s.seeds == (101, 102, 103) and s.routes == 30
    assert (s.driving_score.mean, s.driving_score.sd, s.driving_score.n) == pytest.approx((70.0, 10.0, 3))
    assert (s.neuroncap.mean, s.neuroncap.n) == pytest.approx((2.0, 2)) and s.neuroncap_routes == 3
    assert s.infractions == {"collision_vehicle": 3, "red_light": 1}
    assert s.policy_s_per_step == pytest.approx((0.2 * 300 + 0.1 * 100 + 0.1 * 100) / 500)
    row = seeds_row(s)
    assert "| cv | 101, 102, 103 | 30 | 70.0 ± 10.0 | 101: 70.0, 102: 60.0, 103: 80.0 |" in row
    assert "2.00 ± 1.41 (3)" in row


def test_one_seed_has_sd_zero_and_no_seeds_is_refused():
    assert MeanSd.of([5.0]) == MeanSd(5.0, 0.0, 1)
    assert MeanSd.of([]) is None
    assert summarise_seeds("cv", {101: summary(50.0, None, 0, 0.1, 10)}).neuroncap is None
    with pytest.raises(ValueError, match="no seeds"):
        summarise_seeds("cv", {})
