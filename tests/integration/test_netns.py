"""Multi-host for real: a router, a learner-and-replay host and an actor host in network namespaces this
test creates, joined by veth links whose addresses exist only inside them. The run trains over mutual
TLS with access control; the actors' link is cut for 5 s and restored, and nothing is lost.

Needs root and `ip` (skipped otherwise). The namespaces (and with them the links) are removed even
when the test fails. No traffic leaves the namespaces.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from common.wire.certs import make_certs
from tests.integration.conftest import ROOT, wait_until, write_config

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and iproute2 to create network namespaces")

PORT = 7447
R_L, L_R = "10.77.1.1", "10.77.1.2"  # router <-> learner/replay host
R_A, A_R = "10.77.2.1", "10.77.2.2"  # router <-> actor host


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def hosts():
    tag = f"{os.getpid() % 10000:04d}"
    ns = {"r": f"macr{tag}", "l": f"macl{tag}", "a": f"maca{tag}"}
    try:
        for n in ns.values():
            _ip("netns", "add", n)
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


def test_a_run_across_namespaces_over_mutual_tls_survives_a_cut_link(tmp_path, hosts):
    ns, tag = hosts
    certs = tmp_path / "certs"
    make_certs(certs, ["0"], run="nh", hosts=[R_L, R_A])
    to_l, to_a = f"tls/{R_L}:{PORT}", f"tls/{R_A}:{PORT}"
    config = write_config(tmp_path, to_l, run="nh", bus={"secure": True, "certs": str(certs)},
                          agent={"error_buffer": 1e9}, replay={"commit_interval_s": 0.5},
                          actor={"publish_batch": 16, "publish_interval_s": 0.1})
    run = tmp_path / "runs" / "nh"
    run.mkdir(parents=True)
    shutil.copy(config, run / "config.toml")  # where mac status finds the operator's certificates
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, where: str, *cmd: str) -> None:
        log = open(tmp_path / f"{name}.log", "ab")
        procs[name] = subprocess.Popen(["ip", "netns", "exec", ns[where], sys.executable, *cmd], cwd=ROOT, env=env,
                                       stdout=log, stderr=subprocess.STDOUT)

    def status() -> dict:
        out = subprocess.run(["ip", "netns", "exec", ns["l"], sys.executable, "-m", "mac.cli", "status", "--run", "nh",
                              "--run-dir", str(tmp_path / "runs"), "--connect", to_l, "--json", "--once", "--wait",
                              "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    try:
        start("router", "r", "-m", "mac.cli", "router", "--listen", to_l, "--listen", to_a, "--certs", str(certs))
        time.sleep(2.0)
        start("replay", "l", "-m", "services.replay", "--config", str(config), "--connect", to_l)
        start("learner", "l", "-m", "services.learner", "--config", str(config), "--connect", to_l)
        start("actor", "a", "-m", "services.actor", "--config", str(config), "--connect", to_a, "--id", "0")
        wait_until(lambda: (s := status())["learner"].get("updates", 0) > 0 and s["actors"]
                   and s["actors"][0].get("env_steps", 0) > 0, 180, "training across the namespaces")
        before = status()["replay"]["total_inserted"]
        _ip("-n", ns["a"], "link", "set", f"var{tag}", "down")  # the actor host drops off the network
        time.sleep(5.0)
        _ip("-n", ns["a"], "link", "set", f"var{tag}", "up")
        wait_until(lambda: status()["replay"]["total_inserted"] > before + 200, 120, "the run going on")
        assert all(p.poll() is None for p in procs.values()), {k: p.returncode for k, p in procs.items()}
        procs["actor"].send_signal(signal.SIGTERM)
        assert procs["actor"].wait(60) == 0
        line = (tmp_path / "actor.log").read_text().split("published ")[-1]
        published, resent = int(line.split(" ")[0]), int(line.split("(")[1].split(" ")[0])
        wait_until(lambda: status()["replay"]["total_inserted"] == published, 30, "every published row stored")
        r = status()["replay"]
        assert r["lost"] == 0 and r["missing"] == 0 and r["rejected"] == 0
        print(f"namespaces: published {published}, stored {r['total_inserted']}, lost {r['lost']}, "
              f"duplicates {r['duplicates']}, actor resent {resent}")
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
