"""n-step assembly against hand-computed sums, with termination and truncation inside the window."""

import numpy as np
import pytest

from common.agent.adder import NStepAssembler

G = 0.9


def _feed(asm, rewards, end=None, env=0):
    """Steps with obs = step index; `end` = "terminated" | "truncated" on the last step."""
    rows = []
    for t, r in enumerate(rewards):
        last = t == len(rewards) - 1
        rows += asm.add(env, np.array([t]), np.array([t]), r, np.array([t + 1]),
                        terminated=last and end == "terminated", truncated=last and end == "truncated")
    return rows


def test_full_windows_sum_n_rewards_and_point_n_steps_ahead():
    asm = NStepAssembler(1, 3, G)
    rows = _feed(asm, [1.0, 2.0, 3.0, 4.0, 5.0])
    assert [int(r.obs[0]) for r in rows] == [0, 1, 2]
    assert rows[0].reward == pytest.approx(1 + G * 2 + G * G * 3)
    assert rows[2].reward == pytest.approx(3 + G * 4 + G * G * 5)
    assert [int(r.next_obs[0]) for r in rows] == [3, 4, 5]
    assert all(r.n_steps == 3 and not r.terminated and not r.truncated for r in rows)
    assert asm.pending(0) == 2


def test_termination_inside_the_window_flushes_shorter_rows_without_bootstrap():
    asm = NStepAssembler(1, 3, G)
    rows = _feed(asm, [1.0, 2.0, 10.0, 4.0], end="terminated")
    # full row for t=0 (r0..r2); at the end t=1..3 flush with 3, 2 and 1 steps
    assert [(int(r.obs[0]), r.n_steps) for r in rows] == [(0, 3), (1, 3), (2, 2), (3, 1)]
    assert rows[2].reward == pytest.approx(10 + G * 4)
    assert rows[3].reward == pytest.approx(4.0)
    assert all(r.terminated and not r.truncated for r in rows[1:])
    assert all(int(r.next_obs[0]) == 4 for r in rows[1:])
    assert asm.pending(0) == 0


def test_truncation_inside_the_window_bootstraps_from_the_last_obs():
    asm = NStepAssembler(1, 4, G)
    rows = _feed(asm, [1.0, 1.0], end="truncated")
    assert [(r.n_steps, r.truncated, r.terminated) for r in rows] == [(2, True, False), (1, True, False)]
    assert rows[0].reward == pytest.approx(1 + G)
    assert all(int(r.next_obs[0]) == 2 for r in rows)


def test_envs_are_independent_and_n1_is_one_step():
    asm = NStepAssembler(2, 2, G)
    assert _feed(asm, [1.0], env=0) == []
    rows1 = _feed(asm, [5.0, 6.0], env=1)
    assert len(rows1) == 1 and rows1[0].reward == pytest.approx(5 + G * 6)
    assert asm.pending(0) == 1
    one = NStepAssembler(1, 1, G)
    rows = _feed(one, [3.0, 4.0])
    assert [(r.reward, r.n_steps) for r in rows] == [(3.0, 1), (4.0, 1)]
    with pytest.raises(ValueError, match="n must be"):
        NStepAssembler(1, 0, G)
