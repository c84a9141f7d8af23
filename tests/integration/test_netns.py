"""Multi-host for real: a router, a learner-and-replay host and an actor host in network namespaces this
test creates, joined by veth links whose addresses exist only inside them. The runs train over mutual
TLS with access control; the actors' link is cut and restored, and nothing is lost.

Needs root and `ip` (skipped otherwise). The namespaces (and with them the links) are removed even
when a test fails, and every process a test started is stopped. No traffic leaves the namespaces.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.wire.certs import make_certs
from tests.integration.conftest import ROOT, wait_until, write_config

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 to create network namespaces")

log = logging.getLogger(__name__)

PORT = 7447
R_L, L_R = "10.77.1.1", "10.77.1.2"  # router <-> learner/replay host
R_A, A_R = "10.77.2.1", "10.77.2.2"  # router <-> actor host
ACTOR_IDS = ("0", "1")  # certificates for both; a test starts those it needs


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def hosts():
    tag = f"{os.getpid() % 10000:04d}"
    ns = {"r": f"macr{tag}", "l": f"macl{tag}", "a": f"maca{tag}"}
    try:
        for n in ns.values():
            try:
                _ip("netns", "add", n)
            except subprocess.CalledProcessError as exc:  # root without the right to (a container, say)
                pytest.skip(f"cannot create a network namespace here: {exc.stderr.decode().strip()}")
            _ip("-n", n, "link", "set", "lo", "up")
        for side, (r_addr, o_addr) in (("l", (R_L, L_R)), ("a", (R_A, A_R))):
            r_if, o_if = f"vr{side}{tag}", f"v{side}r{tag}"
            _ip("link", "add", r_if, "type", "veth", "peer", "name", o_if)
            _ip("link", "set", r_if, "netns", ns["r"])
            _ip("link", "set", o_if, "netns", ns[side])
            _ip("-n", ns["r"], "addr", "add", f"{r_addr}/24", "dev", r_if)
            _ip("-n", ns[side], "addr", "add", f"{o_addr}/24", "dev", o_if)
            _ip("-n", ns["r"], "link", "set", r_if, "up")
            _ip("-n", ns[side], "link", "set", o_if, "up")
        yield ns, tag
    finally:
        for n in ns.values():
            subprocess.run(["ip", "netns", "del", n], capture_output=True)


class LockedRun:
    """One run on the locked bus (mutual TLS + access control) across the three namespaces: the router in
    `r`, replay and learner in `l`, actors in `a`. Services are real processes (`ip netns exec`)."""

    def __init__(self, tmp_path: Path, ns: dict[str, str], tag: str):
        self.tmp, self.ns, self.tag = tmp_path, ns, tag
        self.certs = tmp_path / "certs"
        make_certs(self.certs, list(ACTOR_IDS), run="nh", hosts=[R_L, R_A])
        self.to_l, self.to_a = f"tls/{R_L}:{PORT}", f"tls/{R_A}:{PORT}"
        self.config = write_config(tmp_path, self.to_l, run="nh", bus={"secure": True, "certs": str(self.certs)},
                                   agent={"error_buffer": 1e9}, replay={"commit_interval_s": 0.5},
                                   actor={"publish_batch": 16, "publish_interval_s": 0.1})
        run = tmp_path / "runs" / "nh"
        run.mkdir(parents=True)
        shutil.copy(self.config, run / "config.toml")  # where mac status finds the operator's certificates
        self.env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        self.procs: dict[str, subprocess.Popen] = {}
        self._status: subprocess.Popen | None = None
        self._lines = threading.Condition()
        self._line: tuple[float, dict] | None = None  # (when read, the summary)

    def start(self, name: str, where: str, *cmd: str) -> None:
        out = open(self.tmp / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen(["ip", "netns", "exec", self.ns[where], sys.executable, *cmd], cwd=ROOT,
                                            env=self.env, stdout=out, stderr=subprocess.STDOUT)

    def start_run(self, actors: tuple[str, ...]) -> None:
        """Router, then replay and learner on the learner host, then `actors` on the actor host."""
        self.start("router", "r", "-m", "mac.cli", "router", "--listen", self.to_l, "--listen", self.to_a,
                   "--certs", str(self.certs))
        time.sleep(2.0)
        self.start("replay", "l", "-m", "services.replay", "--config", str(self.config), "--connect", self.to_l)
        self.start("learner", "l", "-m", "services.learner", "--config", str(self.config), "--connect", self.to_l)
        for sid in actors:
            self.start(f"actor{sid}", "a", "-m", "services.actor", "--config", str(self.config), "--connect",
                       self.to_a, "--id", sid)

    def status(self) -> dict:
        """The newest line of a `mac status --json` left running on the learner host (the operator's
        certificate), read after this call: starting one per look costs seconds on a busy machine."""
        if self._status is None:
            self._status = subprocess.Popen(
                ["ip", "netns", "exec", self.ns["l"], sys.executable, "-m", "mac.cli", "status", "--run", "nh",
                 "--run-dir", str(self.tmp / "runs"), "--connect", self.to_l, "--json"],
                cwd=ROOT, env=self.env, stdout=subprocess.PIPE, stderr=open(self.tmp / "status.log", "ab"), text=True)
            threading.Thread(target=self._read_status, args=(self._status,), daemon=True).start()
        asked = time.monotonic()
        with self._lines:
            ok = self._lines.wait_for(lambda: self._line is not None and self._line[0] > asked, 60)
        assert ok, f"no status line for 60 s: {(self.tmp / 'status.log').read_text()[-2000:]}"
        return self._line[1]

    def _read_status(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            if line.startswith("{"):
                with self._lines:
                    self._line = (time.monotonic(), json.loads(line))
                    self._lines.notify_all()

    def actors_link(self, state: str) -> None:
        """Take the actor host's only link down (it drops off the network) or bring it back up."""
        _ip("-n", self.ns["a"], "link", "set", f"var{self.tag}", state)

    def alive(self) -> dict[str, int | None]:
        return {k: p.poll() for k, p in self.procs.items()}

    def stop_actor(self, sid: str) -> tuple[int, int, int]:
        """SIGTERM one actor; (published, resent, received by the replay) from its closing log line."""
        proc = self.procs[f"actor{sid}"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, (self.tmp / f"actor{sid}.log").read_text()[-2000:]
        text = (self.tmp / f"actor{sid}.log").read_text()
        m = re.findall(r"published (\d+) transitions \((\d+) resent\), the replay received (\d+)", text)
        assert m, f"actor {sid} logged no closing line: {text[-2000:]}"
        published, resent, received = (int(x) for x in m[-1])
        return published, resent, received

    def close(self) -> None:
        if self._status is not None:
            self.procs["status"] = self._status
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def locked_run(tmp_path, hosts):
    run = LockedRun(tmp_path, *hosts)
    try:
        yield run
    finally:  # before `hosts` removes the namespaces
        run.close()


def test_a_run_across_namespaces_over_mutual_tls_survives_a_cut_link(locked_run):
    r = locked_run
    r.start_run(actors=("0",))
    wait_until(lambda: (s := r.status())["learner"].get("updates", 0) > 0 and s["actors"]
               and s["actors"][0].get("env_steps", 0) > 0, 180, "training across the namespaces")
    before = r.status()["replay"]["total_inserted"]
    r.actors_link("down")
    time.sleep(5.0)
    r.actors_link("up")
    wait_until(lambda: r.status()["replay"]["total_inserted"] > before + 200, 120, "the run going on")
    assert all(rc is None for rc in r.alive().values()), r.alive()
    published, resent, _received = r.stop_actor("0")
    wait_until(lambda: r.status()["replay"]["total_inserted"] == published, 30, "every published row stored")
    s = r.status()["replay"]
    assert s["lost"] == 0 and s["missing"] == 0 and s["rejected"] == 0
    log.info("namespaces: published %d, stored %d, lost %d, duplicates %d, actor resent %d", published,
             s["total_inserted"], s["lost"], s["duplicates"], resent)


CUT_S = 10.0


def test_two_actors_on_a_third_host_rejoin_by_themselves_after_a_10s_cut_and_every_row_is_durable(locked_run):
    """Router, learner host and actor host (two actors) apart; the actor host is cut off for 10 s. The cut
    is real (the replay gets nothing meanwhile), training goes on after it, both actors come back without
    a restart, and the replay's received and durable marks end up covering every row they published."""
    r = locked_run
    r.start_run(actors=ACTOR_IDS)
    wait_until(lambda: (s := r.status())["learner"].get("updates", 0) > 0 and len(s["actors"]) == len(ACTOR_IDS)
               and all(a.get("published", 0) > 0 for a in s["actors"]), 180, "both actors training the learner")
    before = r.status()
    assert len(before["actors"]) == len(ACTOR_IDS), before["actors"]
    pids = {k: p.pid for k, p in r.procs.items()}

    r.actors_link("down")
    down_at = time.monotonic()
    time.sleep(1.0)  # what was in flight when the link went lands (or not) meanwhile
    early = r.status()
    time.sleep(max(0.0, down_at + CUT_S - 1.5 - time.monotonic()))
    late = r.status()
    time.sleep(max(0.0, down_at + CUT_S - time.monotonic()))
    r.actors_link("up")
    cut_s = time.monotonic() - down_at
    up_at = time.monotonic()
    assert late["replay"]["time"] > early["replay"]["time"] + 3.0, "the replay's stats stopped: not the cut meant"
    assert late["replay"]["total_inserted"] == early["replay"]["total_inserted"], "rows arrived over a cut link"
    stamps = {a["id"]: a["time"] for a in early["actors"]}
    assert {a["id"]: a["time"] for a in late["actors"]} == stamps, "actor stats crossed a cut link"

    updates = late["learner"]["updates"]
    seen = {a["id"]: a["published"] for a in before["actors"]}
    wait_until(lambda: (s := r.status())["learner"]["updates"] > updates + 20
               and s["replay"]["total_inserted"] > late["replay"]["total_inserted"] + 200
               and all(a["published"] > seen[a["id"]] + 100 for a in s["actors"]), 90,
               "training going on and both actors publishing again after the link came back")
    rejoined_s = time.monotonic() - up_at
    assert r.alive() == {k: None for k in r.procs} and {k: p.pid for k, p in r.procs.items()} == pids

    totals = {sid: r.stop_actor(sid) for sid in ACTOR_IDS}
    for sid, (published, _resent, received) in totals.items():
        assert received == published, f"actor {sid}: published {published}, the replay received {received}"
    published = sum(t[0] for t in totals.values())
    wait_until(lambda: (s := r.status()["replay"])["total_inserted"] == published and s["not_durable"] == 0, 30,
               f"all {published} published rows stored and durable")
    s = r.status()["replay"]
    assert s["lost"] == 0 and s["missing"] == 0 and s["rejected"] == 0 and s["persist_errors"] == 0, s
    log.info("three hosts, %.1f s cut: actors back %.1f s after it; published %s, stored %d, durable all, "
             "lost %d, duplicates %d, resent %s", cut_s, rejoined_s, {k: t[0] for k, t in totals.items()},
             s["total_inserted"], s["lost"], s["duplicates"], {k: t[1] for k, t in totals.items()})
