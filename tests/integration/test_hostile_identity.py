"""A hostile holder of one identity on a live locked run: what it may file, and what it may not make anyone believe."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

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
        # the compose stack's lock check (make compose-test) does the same on the live stack
        from deploy.compose_check import locked

        assert locked(tls, run, str(certs), "0")["actor_puts"] == "no effect"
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


# ------------------------------------------------------------------------------------- the default transport
HOSTILE = """
import json, sys, zenoh
c = zenoh.Config()
for k, v in (("mode", "client"), ("connect/endpoints", [sys.argv[1]]), ("scouting/multicast/enabled", False)):
    c.insert_json5(k, json.dumps(v))
try:
    s = zenoh.open(c)
except Exception as exc:
    print("refused:", exc)
    sys.exit(3)
s.put(sys.argv[2], sys.argv[3].encode("latin-1"))
s.close()
print("sent")
"""


def _listening_tcp_of(pid: int) -> set[str]:
    """The TCP ports process `pid` listens on (its socket inodes among /proc/net/tcp*'s LISTEN rows)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                ports.add(f[1])
    return ports


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="plays another local user: needs root")
def test_the_default_bus_is_a_socket_only_the_runs_user_can_open(tmp_path):
    """`mac up` without --listen used to listen on tcp/127.0.0.1:7447, where any local user (or host-network
    container) could send shutdown or forge weights. Its default is now a Unix socket in a 0700 folder of the
    run: another user gets no session, the run's own services and mac status do."""
    base = Path(tempfile.mkdtemp(prefix="mac-hostile-"))  # others may enter it, as a home or /srv might allow
    base.chmod(0o755)
    run, run_dir = "local", base / "runs"
    try:
        config = write_config(tmp_path, bus.free_tcp_endpoint(), run=run, agent={"error_buffer": 1e9})
        config.write_text("\n".join(ln for ln in config.read_text().splitlines() if not ln.startswith("listen"))
                          + "\n")  # the defaults' transport
        up = mac("up", "--actors", "1", "--config", str(config), "--run-dir", str(run_dir), "--detach")
        assert up.returncode == 0, up.stderr[-3000:]
        try:
            state = read_state(run_dir / run)
            endpoint = state["listen"]
            assert endpoint.startswith("unixsock-stream/"), f"mac up's default transport is {endpoint}"
            sock = Path(endpoint.removeprefix("unixsock-stream/"))
            assert sock.is_socket() and (run_dir / run).resolve() in sock.parents
            assert stat.S_IMODE(sock.parent.stat().st_mode) == 0o700
            assert _listening_tcp_of(state["supervisor_pid"]) == set(), "the supervisor listens on TCP"
            # another local user: no session, so no shutdown
            hostile = subprocess.run(["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", "--",
                                      sys.executable, "-c", HOSTILE, endpoint, protocol.Keys(run).control,
                                      protocol.encode_control("shutdown").decode("latin-1")],
                                     capture_output=True, text=True, timeout=60, cwd="/")
            assert hostile.returncode == 3, (hostile.stdout, hostile.stderr[-2000:])
            wait_until(lambda: _status(run, run_dir).get("replay", {}).get("total_inserted", 0) > 0, 180,
                       "the run training over its socket")
            assert (read_state(run_dir / run) or {}).get("status") == "running"
        finally:
            down = mac("down", "--run", run, "--run-dir", str(run_dir))
        assert down.returncode == 0, down.stderr
        assert not runlock.holders(run_dir / run)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _status(run: str, run_dir: Path) -> dict:
    out = mac("status", "--run", run, "--run-dir", str(run_dir), "--json", "--once", "--wait", "3")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_an_explicit_tcp_listen_is_still_what_mac_up_uses(tmp_path, endpoint):
    run, run_dir = "tcp", tmp_path / "runs"
    config = write_config(tmp_path, bus.free_tcp_endpoint(), run=run)
    up = mac("up", "--actors", "1", "--config", str(config), "--listen", endpoint, "--detach")
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        assert (read_state(run_dir / run) or {}).get("listen") == endpoint
        assert not (run_dir / run / "bus").exists()
        wait_until(lambda: _status(run, run_dir).get("learner"), 120, "the learner's stats over TCP")
    finally:
        down = mac("down", "--run", run, "--run-dir", str(run_dir))
    assert down.returncode == 0, down.stderr


# --------------------------------------------------------------------------------------- revoking an identity
def test_a_revoked_actor_keeps_its_files_and_gets_nothing_through(tmp_path):
    """actor-1's key is stolen (a copy of its pair survives). `mac certs --revoke actor-1` drops its rules from
    the router's acl.json: a router started on them lets the thief connect (the certificate still verifies) but
    passes none of its messages, while actor-0 goes on."""
    folder, run = tmp_path / "certs", "rv"
    ids = make_certs(folder, 2, run=run)
    stolen = tmp_path / "stolen"
    stolen.mkdir(mode=0o700)
    for f in (ids["actor-1"].cert, ids["actor-1"].key, ids["actor-1"].ca):
        shutil.copy(f, stolen / f.name)
    out = mac("certs", "--out", str(folder), "--run", run, "--revoke", "actor-1")
    assert out.returncode == 0, out.stderr[-2000:]
    endpoint = bus.free_tls_endpoint()
    proc = _router_proc(tmp_path, "--listen", endpoint, "--certs", str(folder))
    keys = protocol.Keys(run)
    try:
        replay_tls = load_identity(folder, "replay").tls
        wait_until(lambda: proc.poll() is not None or _connects(endpoint, replay_tls), 30, "the router to listen")
        assert proc.poll() is None, (tmp_path / "router.log").read_text()
        got: list[tuple[str, bytes]] = []
        block = zenoh.CongestionControl.BLOCK
        with bus.open_session(mode="client", connect=[endpoint], tls=replay_tls) as replay, \
                bus.open_session(mode="client", connect=[endpoint], tls=load_identity(folder, "operator").tls) as op, \
                bus.open_session(mode="client", connect=[endpoint], tls=load_identity(folder, "actor-0").tls) as a0, \
                bus.open_session(mode="client", connect=[endpoint],
                                 tls=load_identity(stolen, "actor-1").tls) as thief:
            replay.declare_subscriber(keys.transitions_all, lambda s: got.append((str(s.key_expr),
                                                                                  s.payload.to_bytes())))
            bus.wait_for_subscriber(a0, keys.transitions("0"), 10.0)
            a0.put(keys.transitions("0"), b"legit", congestion_control=block)
            wait_until(lambda: (keys.transitions("0"), b"legit") in got, 10, "actor-0's batch")
            for key in (keys.transitions("1"), keys.stats("actor", "1"), keys.control):
                thief.put(key, b"forged", congestion_control=block)
            token = thief.liveliness().declare_token(keys.alive("actor", "1"))
            a0.put(keys.transitions("0"), b"fence", congestion_control=block)
            wait_until(lambda: (keys.transitions("0"), b"fence") in got, 10, "actor-0's fence")
            with pytest.raises(TimeoutError):
                bus.wait_for_liveliness(op, keys.alive("actor", "1"), timeout_s=1.0)
            token.undeclare()
        assert [p for _, p in got] == [b"legit", b"fence"]
    finally:
        assert _stop(proc) == 0


# ------------------------------------------------------------------------------------ the compose stack's lock
DEPLOY = ROOT / "deploy"


def _service_blocks(text: str) -> dict[str, str]:
    """Top-level `services:` entries of a compose file, as their text (no YAML reader needed)."""
    body = text.split("\nservices:\n", 1)[1].split("\nvolumes:", 1)[0]
    blocks: dict[str, str] = {}
    for chunk in ("\n" + body).split("\n  ")[1:]:
        if chunk and not chunk.startswith(" ") and chunk.split(":", 1)[0].isidentifier():
            name = chunk.split(":", 1)[0]
            blocks[name] = chunk
        elif blocks:
            blocks[list(blocks)[-1]] += "\n  " + chunk
    return blocks


def test_compose_services_run_without_capabilities_and_never_see_the_ca_key():
    text = (DEPLOY / "docker-compose.yml").read_text()
    anchor = text.split("x-mac-service: &mac-service", 1)[1].split("\nservices:", 1)[0]
    assert "cap_drop: [ALL]" in anchor and '"no-new-privileges:true"' in anchor, anchor
    added = anchor.split("cap_add: [", 1)[1].split("]", 1)[0].replace(" ", "").split(",")
    assert set(added) <= {"CHOWN", "DAC_OVERRIDE", "FOWNER", "SETUID", "SETGID", "KILL"}, added  # KILL: tini
    blocks = _service_blocks(text)
    assert set(blocks) == {"router", "replay", "learner", "evaluator", "actor"}
    for name, block in blocks.items():
        assert "<<: *mac-service" in block, name
        assert "cap_add" not in block and "privileged" not in block and "security_opt" not in block, name
        assert "ca.key" not in block and "certs-ca" not in block, name
    for f in ("docker-compose.yml", "docker-compose.podman.yml"):
        assert "cap_add" not in (DEPLOY / f).read_text().split("\nservices:", 1)[1], f
    last = (DEPLOY / "entrypoint.sh").read_text().rstrip().splitlines()[-1]
    assert "--no-new-privs" in last and "--inh-caps=-all" in last, last


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="entrypoint.sh drops root: run as root")
def test_the_entrypoint_leaves_the_service_no_capability_and_no_way_back_to_root(tmp_path):
    base = Path(tempfile.mkdtemp(prefix="mac-entry-"))
    base.chmod(0o755)
    try:
        make_certs(base / "certs", 1, run="compose")
        env = {"PATH": os.environ["PATH"], "MAC_IDENTITY": "replay", "MAC_CERTS_IN": str(base / "certs"),
               "MAC_CERTS_DIR": str(base / "held"), "MAC_USER": "nobody"}
        out = subprocess.run(["sh", str(DEPLOY / "entrypoint.sh"), "grep", "-E", "^(CapEff|CapPrm|NoNewPrivs)",
                              "/proc/self/status"], env=env, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        status = dict(line.split(":\t") for line in out.stdout.splitlines())
        assert status == {"CapPrm": "0000000000000000", "CapEff": "0000000000000000", "NoNewPrivs": "1"}, status
        assert sorted(os.listdir(base / "held")) == ["ca.pem", "replay.key", "replay.pem"]
    finally:
        shutil.rmtree(base, ignore_errors=True)
