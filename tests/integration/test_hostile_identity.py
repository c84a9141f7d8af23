"""A hostile holder of one identity on a live locked run: what it may file, and what it may not make anyone believe."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
import zenoh

from common.runtime import runlock
from common.runtime.runs import read_state
from common.stats import StatsBoard
from common.wire import bus, protocol
from common.wire.certs import load_identity, make_certs
from tests.integration.conftest import ROOT, wait_until, write_config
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


# ------------------------------------------------------------------------------ a router started without rules
def _router_proc(tmp_path, *args: str) -> subprocess.Popen:
    log = open(tmp_path / "router.log", "ab")
    return subprocess.Popen([sys.executable, "-m", "mac.cli", "router", *args], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _connects(endpoint: str, tls) -> bool:
    try:
        with bus.open_session(mode="client", connect=[endpoint], tls=tls):
            return True
    except zenoh.ZError:
        return False


def test_a_locked_router_without_access_rules_refuses_to_start(tmp_path):
    """--certs without acl.json used to serve mutual TLS with no access control at all: any actor's certificate
    could then put weights and control. Now it stops at once and says which file is missing and which flag
    (--no-acl) asks for that on purpose."""
    folder = tmp_path / "certs"
    ids = make_certs(folder, 1)  # no --run: no acl.json
    endpoint = bus.free_tls_endpoint()
    proc = _router_proc(tmp_path, "--listen", endpoint, "--certs", str(folder))
    try:
        wait_until(lambda: proc.poll() is not None or _connects(endpoint, ids["actor-0"].tls), 30,
                   "the router to exit (or to let actor-0 in)")
        assert proc.poll() is not None, "a router without access rules let actor-0 in"
    finally:
        code = _stop(proc)
    log = (tmp_path / "router.log").read_text()
    assert code != 0 and str(folder / "acl.json") in log and "--no-acl" in log, log

    proc = _router_proc(tmp_path, "--listen", endpoint, "--certs", str(folder), "--no-acl")  # asked for on purpose
    try:
        wait_until(lambda: proc.poll() is not None or _connects(endpoint, ids["actor-0"].tls), 30, "--no-acl router")
        assert proc.poll() is None, (tmp_path / "router.log").read_text()
    finally:
        assert _stop(proc) == 0
    assert "without access control" in (tmp_path / "router.log").read_text().lower()


def test_the_router_bounds_messages_by_default_and_by_flag(tmp_path):
    from common.config import BusConfig
    from mac.router_cmd import router_config

    cfg = router_config(None, [bus.free_tcp_endpoint()])
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == BusConfig.max_message_size

    endpoint = bus.free_tcp_endpoint()
    proc = _router_proc(tmp_path, "--listen", endpoint, "--max-message-size", str(256 << 10))
    try:
        wait_until(lambda: proc.poll() is not None or _connects(endpoint, None), 30, "the router to listen")
        assert proc.poll() is None, (tmp_path / "router.log").read_text()
        key = protocol.Keys("big").transitions("0")
        got: list[bytes] = []
        with bus.open_session(mode="client", connect=[endpoint]) as reader, \
                bus.open_session(mode="client", connect=[endpoint]) as writer:
            reader.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
            bus.wait_for_subscriber(writer, key, 10.0)
            block = zenoh.CongestionControl.BLOCK
            writer.put(key, b"x" * (512 << 10), congestion_control=block)  # over the bound, on a fresh link
            writer.put(key, b"fence", congestion_control=block)
            wait_until(lambda: b"fence" in got, 10, "the fence")
        assert got == [b"fence"]
    finally:
        assert _stop(proc) == 0
