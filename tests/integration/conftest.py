"""Fixtures for integration tests: real Zenoh sessions on free loopback ports, real service processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from common.service import service_command
from common.stats import StatsBoard

ROOT = Path(__file__).resolve().parents[2]


def write_config(tmp_path: Path, endpoint: str, run: str = "it", **sections) -> Path:
    """A small, fast run config (tiny replay, frequent stats) with per-test sections merged in."""
    base = {
        "": {"run": run, "run_dir": str(tmp_path / "runs"), "listen": endpoint, "stats_interval_s": 0.5},
        "agent": {"capacity": 20000, "min_size_to_sample": 128},
        "replay": {"snapshot_interval_s": 0},
        "learner": {"checkpoint_interval_s": 0, "publish_every": 10},
        "actor": {"publish_interval_s": 0.2, "publish_batch": 32},
        "env": {"max_episode_steps": 200},
        "supervisor": {"restart_backoff_s": 0.5, "stop_timeout_s": 30.0},
        "evaluator": {"enabled": False},  # tests of the evaluator turn it on
    }
    for name, values in sections.items():
        base.setdefault(name, {}).update(values)
    lines = [f"{k} = {json.dumps(v)}" for k, v in base.pop("").items()]
    for name, values in base.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = tmp_path / "mac.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def config_over(base: dict, tmp_path: Path, endpoint: str, run: str, **sections) -> Path:
    """write_config with a test file's own `base` sections, then the test's `sections`, merged key by key."""
    merged = {k: dict(v) for k, v in base.items()}
    for k, v in sections.items():
        merged.setdefault(k, {}).update(v)
    return write_config(tmp_path, endpoint, run=run, **merged)


class ServiceProcs:
    """Starts `python -m services.<name>` processes and makes sure none outlives the test."""

    def __init__(self, tmp_path: Path):
        self.tmp_path = tmp_path
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, config: Path, endpoint: str, sid: str = "0", resume: bool = False):
        log = open(self.tmp_path / f"{name}-{sid}.log", "ab")
        cmd = service_command(name, config, endpoint, sid, resume)
        env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        self.procs.append(proc)
        return proc

    def stop(self, proc: subprocess.Popen, timeout: float = 30.0) -> int:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        return proc.wait(timeout)

    def log(self, name: str, sid: str = "0") -> str:
        return (self.tmp_path / f"{name}-{sid}.log").read_text(errors="replace")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.fixture
def services(tmp_path):
    procs = ServiceProcs(tmp_path)
    yield procs
    procs.close()


class StatsWatch:
    """Latest stats per (service, id) of one run, seen from the test's own session."""

    def __init__(self, session, run: str):
        self.board = StatsBoard(session, run)

    def get(self, service: str, sid: str = "0") -> dict:
        """The service's latest stats; raises NotSeenYet (which `wait` keeps waiting on) before its first."""
        st = self.board.get(service, sid)
        if not st:
            raise NotSeenYet(f"{service}/{sid}")
        return st

    def wait(self, predicate, timeout: float = 60.0, what: str = "condition") -> None:
        """Poll `predicate(self)` until true. Only "no stats from that service yet" is waited out: any
        other error of the predicate (a misspelt field, a None compared) raises at once."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if predicate(self):
                    return
            except NotSeenYet:
                pass
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}; last stats: {self.board.latest()}")


class NotSeenYet(LookupError):
    """No stats from that service have arrived yet."""


def wait_until(predicate, timeout: float = 30.0, what: str = "condition"):
    """The predicate's first truthy value within `timeout` seconds (AssertionError past it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
