"""The sweep's pure parts against hand computations: the xi profile, the slack, pooling seeds."""

import pytest

from common.agent.evaluate import Episode, EvalResult, xi_profile
from common.agent.sweep import CONDITIONS, PROFILE_EDGES, pool_profiles, pool_rows, robustness_row, slack_m, sweep_row


def _ep(seed, outcome, trace, energy=100.0):
    return Episode(seed, 0.0, len(trace), outcome, outcome == "success", None, None, trace, energy)


def test_xi_profile_by_hand():
    a = _ep(0, "success", [(1.5, 0.2), (1.2, 0.4), (0.5, 1.0), (-0.5, 1.0)])
    b = _ep(1, "collision", [(0.7, 0.0), (0.6, 0.0), (0.55, 0.0)])  # three steps in one bin count once
    p = xi_profile([a, b], edges=[0.0, 1.0, 2.0])
    assert p == {"mean_xi": [0.5, pytest.approx(0.3)], "episodes": [2, 1]}  # -0.5 lies outside every bin
    assert xi_profile([b], edges=[1.0, 2.0]) == {"mean_xi": [None], "episodes": [0]}
    with pytest.raises(ValueError, match="ascending"):
        xi_profile([a], edges=[1.0, 0.0])


def test_slack_and_sweep_row():
    assert slack_m(0.50, 0.470) == pytest.approx(0.015)  # the X drone at the paper's gap: 1.5 cm a side
    assert slack_m(0.28, 0.30) == pytest.approx(-0.01)
    res = EvalResult([_ep(0, "success", [(3.0, 0.0), (0.1, 1.0)]), _ep(1, "timeout", [(4.0, 0.0)])])
    row = sweep_row(res, 0.5, 0.47)
    assert row["gap_width_m"] == 0.5 and row["slack_m"] == pytest.approx(0.015) and row["success_rate"] == 0.5
    assert row["energy_per_success_j"] == pytest.approx(200.0)  # both episodes' energy over one success
    assert len(row["xi_profile"]["mean_xi"]) == len(PROFILE_EDGES) - 1
    with pytest.raises(ValueError, match="keep_trace"):
        sweep_row(EvalResult([_ep(0, "success", [])]), 0.5, 0.47)


def test_pooling_seeds_by_hand():
    def row(succ, n, energy_mean, xi_wall, profile):
        return {"gap_width_m": 0.5, "slack_m": 0.1, "episodes": n, "success_rate": succ / n,
                "gap_pass_rate": succ / n, "collision_rate": 1 - succ / n, "energy_j_mean": energy_mean,
                "energy_per_success_j": energy_mean * n / succ if succ else None, "mean_xi_at_wall": xi_wall,
                "xi_onset_distance_m": None, "time_squeezed_s": 0.0,
                "collisions_by_kind": {"wall": n - succ}, "xi_profile": profile}

    a = row(3, 4, 100.0, 0.9, {"mean_xi": [1.0, None], "episodes": [4, 0]})
    b = row(0, 4, 50.0, None, {"mean_xi": [0.0, 0.5], "episodes": [2, 2]})
    (p,) = pool_rows([[a], [b]])
    assert p["success_rate"] == 3 / 8 and p["success_per_run"] == [0.75, 0.0]
    assert p["success_rate_mean"] == pytest.approx(0.375) and p["success_rate_sd"] == pytest.approx(0.375)
    assert p["energy_per_success_j"] == pytest.approx((400 + 200) / 3)  # pooled: all energy over all successes
    assert p["energy_per_success_j_mean"] == pytest.approx(400 / 3) and p["energy_per_success_j_sd"] == 0.0
    assert p["mean_xi_at_wall_mean"] == 0.9  # a run without the figure is left out of the mean
    assert p["collisions_by_kind"]["wall"] == 5
    assert p["xi_profile"] == {"mean_xi": [pytest.approx(4 / 6), 0.5], "episodes": [6, 2]}
    assert pool_profiles([a["xi_profile"]]) == {"mean_xi": [1.0, None], "episodes": [4, 0]}
    with pytest.raises(ValueError, match="other widths"):
        pool_rows([[a], [{**b, "gap_width_m": 0.6}]])


def test_robustness_conditions():
    names = [c.name for c in CONDITIONS]
    assert names[0] == "clean" and len(set(names)) == len(names)
    assert all("|" not in n for n in names)  # they are markdown table cells
    assert [c.env.get("depth_noise") for c in CONDITIONS if "depth_noise" in c.env] == [0.02, 0.05]
    assert any(c.env.get("pixel_dropout") == 0.01 for c in CONDITIONS)
    lateral = next(c for c in CONDITIONS if "gap_lateral" in c.env).env["gap_lateral"]
    assert lateral[0] >= 0.8  # beyond the training scenes' |y| <= 0.8
    assert robustness_row(CONDITIONS[1], None)["skipped"]
