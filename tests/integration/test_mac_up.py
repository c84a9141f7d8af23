"""`mac up` / `mac status` / `mac down` end to end, with real processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from common.runtime.runlock import pid_alive
from common.runtime.runs import read_state
from tests.integration.conftest import ROOT, wait_until, write_config


def mac(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "mac.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env)


def status_json(run: str, run_dir) -> dict:
    out = mac("status", "--run", run, "--run-dir", str(run_dir), "--json", "--once", "--wait", "4")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_up_foreground_until_max_steps(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="fg")
    out = mac("up", "--actors", "2", "--max-steps", "300", "--config", str(config))
    assert out.returncode == 0, out.stderr[-3000:]
    run = tmp_path / "runs" / "fg"
    state = read_state(run)
    assert state["status"] == "stopped"
    assert all(not pid_alive(s["pid"]) for s in state["services"].values() if s["pid"])
    assert (run / "learner" / "checkpoint.pt").exists() and (run / "replay" / "replay.npz").exists()
    assert (run / "config.toml").exists()
    assert "reached --max-steps 300" in out.stderr


@pytest.mark.slow
def test_detached_run_status_kill_restart_down_resume(tmp_path, endpoint):
    # an energy ramp far longer than the run: a resumed actor's envs must go on along it, not from 0
    config = write_config(tmp_path, endpoint, run="det", env={"energy_weight": 1.0, "energy_ramp_steps": RAMP})
    run_dir = tmp_path / "runs"
    run = run_dir / "det"
    up = mac("up", "--actors", "2", "--config", str(config), "--detach")
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        # Every service moves.
        wait_until(lambda: _moving(status_json("det", run_dir)), 120, "all services to move")
        s = status_json("det", run_dir)
        assert {a["id"] for a in s["actors"]} == {"0", "1"}
        assert all(a["env_steps"] > 0 for a in s["actors"])
        assert s["replay"]["size"] > 0 and s["replay"]["total_inserted"] >= s["replay"]["size"]
        assert s["replay"]["rejected"] == 0
        assert s["learner"]["updates"] > 0 and s["learner"]["policy_version"] > 0

        # kill -9 one actor: the supervisor restarts it; learner and replay are unaffected.
        state = read_state(run)
        victim = state["services"]["actor/1"]["pid"]
        others = {k: state["services"][k]["pid"] for k in ("learner/0", "replay/0", "actor/0")}
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: read_state(run)["services"]["actor/1"]["restarts"] == 1
                   and read_state(run)["services"]["actor/1"]["pid"] not in (None, victim), 60, "actor restart")
        after = read_state(run)["services"]
        assert {k: after[k]["pid"] for k in others} == others
        assert after["actor/1"]["last_exit"] == -signal.SIGKILL
        supervisor_log = (run / "supervisor.log").read_text()
        assert "actor/1 exited with code -9" in supervisor_log and "restarted actor/1" in supervisor_log
        updates_before = status_json("det", run_dir)["learner"]["updates"]
        wait_until(lambda: status_json("det", run_dir)["learner"]["updates"] > updates_before, 60, "learner going on")
    finally:
        down = mac("down", "--run", "det", "--run-dir", str(run_dir))
    assert down.returncode == 0, down.stderr
    state = read_state(run)
    pids = [state["supervisor_pid"]] + [s["pid"] for s in state["services"].values() if s["pid"]]
    assert not any(pid_alive(p) for p in pids)
    ckpt = torch.load(run / "learner" / "checkpoint.pt", weights_only=False)
    updates = ckpt["ddpg"]["updates"]
    assert updates > 0

    # Resume: the counters and weights continue from the checkpoint and the snapshot.
    import numpy as np

    with np.load(run / "replay" / "replay.npz") as z:
        stored = int(z["meta_total_inserted"])
        stored_rows = int(z["meta_size"])
    up = mac("up", "--run", "det", "--run-dir", str(run_dir), "--resume", "--detach", "--listen", endpoint)
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        s = status_json("det", run_dir)
        wait_until(lambda: status_json("det", run_dir)["learner"].get("updates", 0) > updates, 90, "resumed updates")
        s = status_json("det", run_dir)
        assert s["replay"]["total_inserted"] >= stored
        assert s["learner"]["policy_version"] >= updates
        # The ramp goes on: each env counts the run's rows before it (shared over its 2 envs) beside its own steps.
        for a in s["actors"]:
            assert round(a["energy_weight"] * RAMP) - a["env_steps"] >= stored_rows // 2 > 0, (a, stored_rows)
    finally:
        down = mac("down", "--run", "det", "--run-dir", str(run_dir))
    assert down.returncode == 0
    assert "learner resumed from" in (run / "logs" / "learner-0.log").read_text()


RAMP = 10_000_000  # env steps of the energy term's ramp in the detached run's config


def _moving(s: dict) -> bool:
    return (len(s["actors"]) == 2 and all(a.get("env_steps", 0) > 0 for a in s["actors"])
            and s["replay"].get("size", 0) > 0 and s["learner"].get("updates", 0) > 0)


def test_status_of_a_run_that_is_not_up_is_a_clear_error(tmp_path, endpoint):
    out = mac("status", "--run", "nothing", "--run-dir", str(tmp_path), "--connect", endpoint, "--once")
    assert out.returncode == 1
    assert "cannot reach run 'nothing'" in out.stderr and "Traceback" not in out.stderr


def test_mac_up_with_an_inconsistent_config_starts_nothing_and_names_the_field(tmp_path):
    import subprocess
    import sys
    import time

    bad = tmp_path / "bad.toml"
    bad.write_text("[replay]\nerror_buffer = 5.0\n")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "mac.cli", "up", "--config", str(bad), "--run", "badcfg",
                        "--run-dir", str(tmp_path / "runs"), "--actors", "1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and "replay.error_buffer" in r.stderr
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "runs" / "badcfg").exists()  # no run folder, so no process was started


def test_a_state_observation_run_trains_and_leaves_a_policy_file_mac_eval_reads(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="st", env={"obs_mode": "state", "max_episode_steps": 100},
                          agent={"min_size_to_sample": 256})
    out = mac("up", "--actors", "1", "--max-steps", "2000", "--config", str(config))
    assert out.returncode == 0, out.stderr[-3000:]
    policy = tmp_path / "runs" / "st" / "learner" / "policy.pt"
    assert policy.exists()
    ev = mac("eval", "--policy", str(policy), "-n", "2", "--max-steps", "50", "--json")
    assert ev.returncode == 0, ev.stderr[-2000:]
    summary = json.loads(ev.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["morphology"] == "squeezable"
