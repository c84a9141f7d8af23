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
@pytest.mark.parametrize("service, nice", [("actor", 3), ("evaluator", 7)])
def test_a_supervised_service_reads_back_its_configured_niceness(tmp_path, service, nice):
    mine = autogroup_nice(os.getpid())
    with ServiceRun(load_config(None), [(service, "0")], tmp_path, "nice", **{service: {"nice": nice}}) as run:
        pid = run.sup.children[0].pid
        assert pid is not None and pid != os.getpid()
        threads = {os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        # every thread at `nice`, the bus's (made after) included; a thread that asked for less keeps it (with EGL,
        # Mesa's background queue runs at 19)
        assert nice in threads and min(threads) == nice, threads
        if Path(f"/proc/{pid}/autogroup").exists():  # os.nice alone left the group at 0: no yield across services
            assert autogroup_nice(pid) == nice
    assert autogroup_nice(os.getpid()) == mine  # the supervisor's own group is left as it was
