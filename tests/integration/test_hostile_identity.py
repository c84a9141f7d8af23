"""A hostile holder of one identity on a live locked run: what it may file, and what it may not make anyone believe."""

from __future__ import annotations

import json

import pytest
import zenoh

from common.runtime import runlock
from common.runtime.runs import read_state
from common.stats import StatsBoard
from common.wire import bus, protocol
from common.wire.certs import load_identity
from tests.integration.conftest import wait_until, write_config
from tests.integration.test_mac_up import mac

pytestmark = pytest.mark.timeout(400)


def test_an_actor_cannot_file_stats_as_the_replay_and_stop_a_live_run(tmp_path, endpoint):
    """actor-0 may put stats/actor/0 only; it files there a message that says it is the replay with
    total_inserted 10**15. The supervisor must count and drop it, not take it for max_steps reached."""
    run, run_dir = "hostile", tmp_path / "runs"
    config = write_config(tmp_path, endpoint, run=run, agent={"error_buffer": 1e9},
                          actor={"publish_batch": 16, "publish_interval_s": 0.1})
    up = mac("up", "--actors", "1", "--config", str(config), "--detach", "--secure", "--max-steps", "100000000")
    assert up.returncode == 0, up.stderr[-3000:]
    tls = "tls/" + endpoint.split("/", 1)[1]
    certs = run_dir / run / "certs"
    keys = protocol.Keys(run)
    try:
        with bus.open_session(mode="client", connect=[tls], tls=load_identity(certs, "operator").tls) as op:
            board = StatsBoard(op, run)
            wait_until(lambda: board.get("replay", "0").get("total_inserted", 0) > 0, 180, "the replay inserting")
            with bus.open_session(mode="client", connect=[tls], tls=load_identity(certs, "actor-0").tls) as evil:
                own = keys.stats("actor", "0")  # the one stats key actor-0 may put
                pub = evil.declare_publisher(own, congestion_control=zenoh.CongestionControl.BLOCK)
                bus.wait_matched(pub, own, 10.0)
                forged = protocol.encode_stats("replay", "0", {"total_inserted": 10**15, "size": 10**15})
                for _ in range(5):
                    pub.put(forged)

                def stopped() -> bool:
                    return (read_state(run_dir / run) or {}).get("status") in ("stopping", "stopped", "failed")

                wait_until(lambda: stopped() or board.get("supervisor", "0").get("stats_rejected", 0) >= 1
                           and board.rejected >= 1, 60, "the forged stats to be rejected (or to stop the run)")
                assert not stopped(), "forged replay stats from actor-0 stopped the run (max_steps 'reached')"
            assert board.get("replay", "0").get("total_inserted", 0) < 10**15
        out = mac("status", "--run", run, "--run-dir", str(run_dir), "--json", "--once", "--wait", "3")
        assert out.returncode == 0, out.stderr[-2000:]
        summary = json.loads(out.stdout.strip().splitlines()[-1])
        assert 0 < summary["replay"]["total_inserted"] < 10**15
        assert (read_state(run_dir / run) or {}).get("status") == "running"
    finally:
        down = mac("down", "--run", run, "--run-dir", str(run_dir))
    assert down.returncode == 0, down.stderr
    assert not runlock.holders(run_dir / run)
