"""Faults of a whole run under `mac up`: the learner and the supervisor killed, two `mac up` at once,
`mac down` beside a reused pid, a crash loop. Real processes on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from common.runtime import runlock
from common.runtime.runs import read_state
from common.wire import bus, protocol
from tests.integration.conftest import ROOT, StatsWatch, wait_until, write_config
from tests.integration.test_mac_up import mac

SECTIONS = {"agent": {"error_buffer": 1e9}, "replay": {"commit_interval_s": 0.5},
            "actor": {"publish_batch": 16, "publish_interval_s": 0.1}}


def _plain(text: str) -> str:
    """An error as one line: Typer's boxed panel unwrapped."""
    return " ".join(text.replace("│", " ").split())


def _cmdlines(pids: list[int]) -> list[str]:
    out = []
    for pid in pids:
        try:
            out.append(open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode())
        except OSError:
            pass
    return out


def _count(cmdlines: list[str], module: str) -> int:
    return sum(f"-m {module} " in c for c in cmdlines)


@pytest.fixture
def detached(tmp_path, endpoint):
    """`mac up --detach` of a 2-actor run; `mac down` (and a kill of any leftover) at teardown."""
    started = []

    def up(run: str, *extra: str, **sections):
        merged = {k: dict(v) for k, v in SECTIONS.items()}
        for k, v in sections.items():
            merged.setdefault(k, {}).update(v)
        config = write_config(tmp_path, endpoint, run=run, **merged)
        out = mac("up", "--actors", "2", "--config", str(config), "--detach", *extra)
        started.append(tmp_path / "runs" / run)
        return out

    yield up
    for run in started:
        mac("down", "--run", run.name, "--run-dir", str(run.parent), "--timeout", "30")
        for pid in runlock.holders(run):
            os.kill(pid, signal.SIGKILL)


def test_learner_kill_9_versions_stay_monotonic_and_actors_move_on(tmp_path, endpoint, detached):
    up = detached("lk", learner={"checkpoint_interval_s": 3.0, "publish_every": 10})
    assert up.returncode == 0, up.stderr[-3000:]
    run = tmp_path / "runs" / "lk"
    versions: list[tuple[float, int]] = []
    lock = threading.Lock()

    def on_weights(sample):
        v, _ = protocol.decode_weights(sample.payload.to_bytes())
        with lock:
            versions.append((time.monotonic(), v))

    with bus.open_session(mode="client", connect=[endpoint]) as session:
        session.declare_subscriber(protocol.Keys("lk").weights, on_weights)
        watch = StatsWatch(session, "lk")
        watch.wait(lambda w: w.get("learner")["updates"] > 100 and w.get("learner")["checkpoint_age_s"] < 3.5,
                   180, "learner updates and a checkpoint")
        history = []  # (time, updates) of the learner before the kill
        for _ in range(40):
            history.append((time.monotonic(), watch.get("learner")["updates"]))
            time.sleep(0.2)
        victim = read_state(run)["services"]["learner/0"]["pid"]
        last = watch.get("learner")
        os.kill(victim, signal.SIGKILL)
        killed_at = time.monotonic()
        with lock:
            top_before = max(v for _, v in versions)
        watch.wait(lambda w: w.get("learner")["pid"] != victim, 60, "the restarted learner")
        # the new learner's first broadcast, then every actor acting on it
        wait_until(lambda: any(t > killed_at for t, _ in versions), 60, "weights from the restarted learner")
        with lock:
            first_new_t, first_new = next((t, v) for t, v in versions if t > killed_at)
        watch.wait(lambda w: all(w.get("actor", a)["policy_version"] >= first_new for a in ("0", "1")), 30,
                   "actors on the new weights")
        took_s = time.monotonic() - first_new_t
        restored = watch.get("learner")
    with lock:
        seq = [v for _, v in versions]
    assert first_new > top_before
    assert all(b > a for a, b in zip(seq, seq[1:], strict=False)), "weights versions went backwards"
    assert took_s <= 5.0 + 1.0  # + one stats interval to see it
    text = (run / "logs" / "learner-0.log").read_text()
    resumed = int(text.split("learner resumed from")[-1].split(":")[1].split("updates")[0].strip().replace(",", ""))
    lost_updates = last["updates"] - resumed
    # at most what the learner did in one checkpoint interval (3 s) plus a stats interval and the write
    window_start = history[-1][0] - (3.0 + 1.5)
    allowed = last["updates"] - min(u for t, u in history if t >= window_start)
    assert lost_updates <= allowed + 20, (lost_updates, allowed)
    rate = (history[-1][1] - history[0][1]) / (history[-1][0] - history[0][0])
    print(f"learner kill -9: {lost_updates} updates lost ({lost_updates / max(rate, 1e-9):.1f} s at {rate:.0f}/s), "
          f"versions {top_before} -> {first_new}, actors on new weights {took_s:.1f} s after its first broadcast; "
          f"restored learner at {restored['updates']} updates")


def test_supervisor_kill_9_takes_the_run_down_and_resume_runs_one_of_each(tmp_path, endpoint, detached):
    up = detached("sk")
    assert up.returncode == 0, up.stderr[-3000:]
    run = tmp_path / "runs" / "sk"
    members = runlock.holders(run)
    assert _count(_cmdlines(members), "services.actor") == 2 and len(members) == 5
    sup = read_state(run)["supervisor_pid"]
    os.kill(sup, signal.SIGKILL)
    t0 = time.monotonic()
    wait_until(lambda: not runlock.holders(run), 10, "every process of the run to exit")
    gone_s = time.monotonic() - t0
    assert gone_s <= 5.0, gone_s
    again = mac("up", "--run", "sk", "--run-dir", str(tmp_path / "runs"), "--resume", "--detach", "--listen", endpoint)
    assert again.returncode == 0, again.stderr[-3000:]
    cmd = _cmdlines(runlock.holders(run))
    assert [_count(cmd, m) for m in ("services.replay", "services.learner", "services.actor", "mac.cli supervise")] \
        == [1, 1, 2, 1], cmd
    print(f"supervisor kill -9: all its children gone {gone_s:.1f} s later")


def test_two_mac_up_on_one_run_exactly_one_wins(tmp_path, endpoint):
    cfg = write_config(tmp_path, endpoint, run="dup", **SECTIONS)
    env = {**os.environ, "MUJOCO_GL": "egl"}
    cmds = [[sys.executable, "-m", "mac.cli", "up", "--config", str(cfg), "--detach", "--actors", n] for n in "12"]
    procs = [subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cmds]
    try:
        results = [(p.wait(240), p.stderr.read()) for p in procs]
        codes = sorted(code for code, _ in results)
        assert codes[0] == 0 and codes[1] != 0, results
        winner = [i for i, (code, _) in enumerate(results) if code == 0][0]
        loser_err = _plain(results[1 - winner][1])
        assert "already up" in loser_err and "in use by process(es)" in loser_err
        saved = (tmp_path / "runs" / "dup" / "config.toml").read_text()
        assert f"actors = {winner + 1}" in saved  # the loser wrote nothing
        assert len(read_state(tmp_path / "runs" / "dup")["services"]) == 2 + winner + 1
    finally:
        mac("down", "--run", "dup", "--run-dir", str(tmp_path / "runs"))
    assert runlock.is_free(tmp_path / "runs" / "dup")


def test_mac_down_never_signals_a_process_that_reused_a_recorded_pid(tmp_path, endpoint, detached):
    up = detached("rp")
    assert up.returncode == 0, up.stderr[-3000:]
    run = tmp_path / "runs" / "rp"
    bystander = subprocess.Popen(["sleep", "300"])
    try:
        state = read_state(run)
        state["supervisor_pid"] = bystander.pid  # as if the recorded pids now belonged to someone else
        for s in state["services"].values():
            s["pid"] = bystander.pid
        (run / "state.json").write_text(json.dumps(state))
        down = mac("down", "--run", "rp", "--run-dir", str(tmp_path / "runs"), "--timeout", "60")
        assert down.returncode == 0, down.stderr
        assert bystander.poll() is None  # untouched
        assert not runlock.holders(run)  # and every process of the run is gone
    finally:
        bystander.kill()
        bystander.wait()


def test_a_crash_loop_stops_the_run_with_a_clear_message(tmp_path, endpoint):
    cfg = write_config(tmp_path, endpoint, run="cl", learner={"device": "cuda:7"},  # no such device: exits at once
                       supervisor={"restart_backoff_s": 0.2, "restart_backoff_max_s": 0.5, "max_restarts": 3,
                                   "restart_window_s": 120.0}, **{k: v for k, v in SECTIONS.items()})
    out = mac("up", "--actors", "1", "--config", str(cfg), timeout=240)
    assert out.returncode == 3, out.stderr[-3000:]
    assert "learner/0 exited 4 times within 120 s" in out.stderr
    state = read_state(tmp_path / "runs" / "cl")
    assert state["status"] == "failed" and "learner/0" in state["failed"]
    assert state["services"]["learner/0"]["restarts"] == 3
    assert not runlock.holders(tmp_path / "runs" / "cl")


def test_mac_up_on_a_folder_with_an_older_run_refuses_without_resume_or_fresh(tmp_path, endpoint):
    cfg = write_config(tmp_path, endpoint, run="old", **SECTIONS)
    first = mac("up", "--actors", "1", "--max-steps", "50", "--config", str(cfg))
    assert first.returncode == 0, first.stderr[-2000:]
    again = mac("up", "--actors", "1", "--max-steps", "50", "--config", str(cfg))
    assert again.returncode != 0 and "holds an older run" in _plain(again.stderr)
    fresh = mac("up", "--actors", "1", "--max-steps", "50", "--config", str(cfg), "--fresh")
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    assert "learner resumed" not in (tmp_path / "runs" / "old" / "logs" / "learner-0.log").read_text()
