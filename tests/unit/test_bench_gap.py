"""`benchmarks.figures.cpu_gap`: a system layout's CPU an env step, split against the limit's bare costs."""

from __future__ import annotations

import pytest

from benchmarks.figures import _cpu_shares, cpu_gap, system_limit
from common.config import load_config


def layout(**over):
    base = {"env_steps_per_s": 250.0, "updates_per_s": 130.0, "idle_cores": 0.02,
            "cpu_share": {"actors": 1.1, "learner": 0.76, "replay": 0.04, "router_and_bench": 0.03}}
    return {**base, **over}


PARTS = {"env_step_ms": 2.6, "encode_ms_per_image": 1.0}


def test_the_parts_add_up_to_the_machine_an_env_step():
    cfg = load_config(None)
    g = cpu_gap(layout(), PARTS, system_limit(cfg, PARTS, 200.0, cores=2))
    assert g["total"] == pytest.approx(2 * 1e3 / 250.0)  # 8 ms of two cores an env step
    assert g["bare"] == pytest.approx(system_limit(cfg, PARTS, 200.0, cores=2)["per_step_ms"])
    assert g["actors"] == pytest.approx(1.1e3 / 250 - 3.6)  # 4.4 ms a step against 3.6 bare
    # the learner's CPU an env step against the bare update (5 ms) at the configured ratio (0.5 for the defaults)
    assert g["learner"] == pytest.approx(0.76e3 / 250 - 5.0 * cfg.agent.samples_per_insert / cfg.agent.batch_size)
    assert g["services"] == pytest.approx(0.07e3 / 250)
    assert g["idle"] == pytest.approx(0.02e3 / 250)
    parts = ("bare", "actors", "learner", "services", "idle", "other")
    assert sum(g[k] for k in parts) == pytest.approx(g["total"])
    assert g["other"] == pytest.approx(8.0 - 1e3 * (1.1 + 0.76 + 0.07 + 0.02) / 250)  # what no role accounts for
    assert g["learner_ms_per_update"] == pytest.approx(0.76e3 / 130)
    # the layout's efficiency is the bare cost over the machine's time an env step
    assert g["bare"] / g["total"] == pytest.approx(250.0 / system_limit(cfg, PARTS, 200.0, cores=2)["steps_per_s"])


def test_no_split_without_every_share():
    limit = system_limit(load_config(None), PARTS, 200.0, cores=2)
    assert cpu_gap(layout(cpu_share=None), PARTS, limit) is None
    unread = layout(cpu_share={"actors": None, "learner": 0.7, "replay": 0.04, "router_and_bench": 0.03})
    assert cpu_gap(unread, PARTS, limit) is None  # a process gone or restarted in the window
    assert cpu_gap(layout(env_steps_per_s=0.0), PARTS, limit) is None


def test_cpu_shares_by_role():
    before = {"actors": 1.0 + 2.0, "learner": 5.0, "replay": None, "router_and_bench": 3.0}  # as cpu_by_name sums
    after = {"actors": 2.0 + 3.5, "learner": 6.0, "replay": 1.0, "router_and_bench": 2.5}
    # two actors together; a process not read at one end, or one whose counter went back (a new process under
    # the same id), gives no share rather than a wrong one
    assert _cpu_shares(before, after, 2.0) == {"actors": 1.25, "learner": 0.5, "replay": None,
                                                "router_and_bench": None}
