"""Run and service lifecycle: one replay / learner per folder, `mac up --detach` that gives up cleanly,
the run's config.toml written atomically."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import common.service as service
from common.config import load_config
from common.runtime import runlock
from common.runtime.runs import read_state
from tests.integration.conftest import ROOT, StatsWatch, wait_until, write_config


def mac(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "mac.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env)


# ------------------------------------------------------------------- item 10: a lock per replay / learner folder
@pytest.mark.parametrize("name", ["replay", "learner"])
def test_a_second_service_on_the_same_folder_exits_with_a_clear_error(tmp_path, endpoint, router, services, name):
    config = write_config(tmp_path, endpoint, run="lk")
    folder = tmp_path / "runs" / "lk" / name
    watch = StatsWatch(router, "lk")
    first = services.start(name, config, endpoint)
    wait_until(lambda: f"{name}/0" in watch.board.alive(), 120, f"the first {name} on the bus")

    second = services.start(name, config, endpoint, sid="1")
    wait_until(lambda: second.poll() is not None, 120, f"the second {name} to exit")
    assert second.returncode == getattr(service, "SERVICE_BUSY_EXIT", "SERVICE_BUSY_EXIT missing") == 73
    text = services.log(name, "1")
    assert "Traceback" not in text, text[-3000:]
    assert f"{folder} is in use by {name} process(es) {first.pid}" in text, text[-3000:]
    assert f"{name}/1" not in watch.board.alive()  # it never joined the bus
    assert first.poll() is None and f"{name}/0" in watch.board.alive()  # the first one goes on, undisturbed

    # The lock goes with its process (no stale lock file to clean up): the next one starts.
    assert services.stop(first) == 0
    third = services.start(name, config, endpoint, sid="2", resume=True)
    wait_until(lambda: f"{name}/2" in watch.board.alive(), 120, f"a new {name} after the first stopped")
    assert third.poll() is None


def test_a_run_whose_replay_folder_is_taken_fails_at_once_without_a_restart_loop(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="taken", supervisor={"restart_backoff_s": 0.5, "max_restarts": 5})
    run = tmp_path / "runs" / "taken"
    fd = runlock.try_lock_file(run / "replay" / service.SERVICE_LOCK)  # as a hand-started replay on the folder would
    try:
        out = mac("up", "--actors", "1", "--max-steps", "100", "--config", str(config))
    finally:
        os.close(fd)
    state = read_state(run)
    assert out.returncode == 3, out.stderr[-3000:]
    assert state["status"] == "failed" and state["services"]["replay/0"]["last_exit"] == service.SERVICE_BUSY_EXIT
    assert state["services"]["replay/0"]["restarts"] == 0, state["services"]["replay/0"]
    assert "folder is in use" in state["failed"], state["failed"]


# ------------------------------------------------------------------- item 11: mac up --detach --start-timeout
def test_detach_that_times_out_stops_what_it_started_and_frees_the_lock(tmp_path, endpoint):
    # The learner can never start (no such device): a crash loop that the supervisor never gives up on,
    # so the run can only end by the start timeout.
    config = write_config(tmp_path, endpoint, run="slow", learner={"device": "cuda:99"},
                          supervisor={"restart_backoff_s": 0.2, "restart_backoff_max_s": 0.5, "max_restarts": 10000})
    run = tmp_path / "runs" / "slow"
    up = mac("up", "--actors", "1", "--config", str(config), "--detach", "--start-timeout", "15")
    state = read_state(run) or {}
    pids = [state.get("supervisor_pid")] + [s["pid"] for s in state.get("services", {}).values() if s["pid"]]
    try:
        assert up.returncode == 1, up.stderr[-3000:]
        assert "Traceback" not in up.stderr
        assert "did not all come up within 15 s" in up.stderr and "stopped the run" in up.stderr, up.stderr
        assert state.get("status") in ("stopped", "failed"), state
        assert runlock.is_free(run) and runlock.holders(run) == []
        assert not any(runlock.pid_alive(p) for p in pids), pids
        assert "learner/0 exited" in (run / "supervisor.log").read_text()  # the children had been started
    finally:
        for pid in runlock.holders(run):
            os.kill(pid, signal.SIGKILL)


def test_start_timeout_must_be_positive(tmp_path):
    out = mac("up", "--run", "t0", "--run-dir", str(tmp_path / "runs"), "--detach", "--start-timeout", "0")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "Invalid value for '--start-timeout'" in out.stderr, out.stderr
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------- item 12a: config.toml written atomically
def test_a_write_that_dies_midway_leaves_the_saved_config_whole(tmp_path, endpoint, monkeypatch):
    """A kill or a full disk while `mac up --resume` rewrites config.toml: the old config stays loadable."""
    from typer.testing import CliRunner

    from mac.cli import app

    config = write_config(tmp_path, endpoint, run="aw")
    run = tmp_path / "runs" / "aw"
    run.mkdir(parents=True)
    saved = run / "config.toml"
    saved.write_text(config.read_text())
    before = saved.read_text()
    real_write = Path.write_text

    def dies_midway(self, data, *args, **kwargs):
        if "config.toml" in self.name:
            real_write(self, data[: len(data) // 3], *args, **kwargs)
            raise OSError(28, "No space left on device (injected)")
        return real_write(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", dies_midway)
    result = CliRunner().invoke(app, ["up", "--run", "aw", "--run-dir", str(tmp_path / "runs"), "--resume",
                                      "--detach", "--actors", "3"])
    monkeypatch.undo()
    assert isinstance(result.exception, OSError), result.output
    assert saved.read_text() == before  # whole, and still the old run's
    assert load_config(saved).run == "aw"
    assert sorted(p.name for p in run.iterdir()) == ["config.toml", "run.lock"]  # no temporary file left
    assert runlock.is_free(run)
