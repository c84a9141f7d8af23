"""`actor.nice` (and `evaluator.nice`): a supervised actor (its own session, as every service) lowers its threads
and its session group before it joins the bus, so that on a small host the learner gets the larger share of the
cores."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from benchmarks.figures import ServiceRun
from common.config import load_config
from common.runtime.priority import autogroup_nice


@pytest.mark.slow
def test_a_supervised_actor_reads_back_its_configured_niceness(tmp_path):
    mine = autogroup_nice(os.getpid())
    with ServiceRun(load_config(None), [("actor", "0")], tmp_path, "nice", actor={"nice": 3}) as run:
        pid = run.sup.children[0].pid
        assert pid is not None and pid != os.getpid()
        threads = {os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        # every thread at 3, the bus's (made after) included; a thread that asked for less keeps it (with EGL,
        # Mesa's background queue runs at 19)
        assert 3 in threads and min(threads) == 3, threads
        if Path(f"/proc/{pid}/autogroup").exists():
            assert autogroup_nice(pid) == 3
    assert autogroup_nice(os.getpid()) == mine  # the supervisor's own group is left as it was


@pytest.mark.slow
def test_a_supervised_evaluator_yields_by_its_session_group_too(tmp_path):
    with ServiceRun(load_config(None), [("evaluator", "0")], tmp_path, "nice-eval", evaluator={"nice": 7}) as run:
        pid = run.sup.children[0].pid
        assert pid is not None and pid != os.getpid()
        threads = {os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        assert 7 in threads and min(threads) == 7, threads
        if Path(f"/proc/{pid}/autogroup").exists():  # os.nice alone left the group at 0: no yield across services
            assert autogroup_nice(pid) == 7
