"""Checks of a running MAC stack through `mac status --json --once`, for deploy/compose-test.sh.

    python deploy/compose_check.py wait  --connect tcp/127.0.0.1:17447 --run compose --actors 2 [--min-updates N]
    python deploy/compose_check.py rates --connect tcp/127.0.0.1:17447 --run compose --window 60
    python deploy/compose_check.py mac-up --config deploy/config/mac.toml --actors 2 --warmup 20 --window 60

`wait` returns once every service is moving: N actors whose env steps grow, a replay whose size grows and a learner
whose update count grows, between two looks; with --min-updates the learner's first count must be at least N
(a resumed run). It prints the last summary as one JSON line. `rates` prints env steps/s (all actors) and learner
updates/s over one window, with the load average. `mac-up` starts `mac up --actors N --detach` on a free loopback
port with the same run config, waits and measures the same way, then stops it with `mac down`.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def mac_cmd() -> list[str]:
    """The host's `mac` CLI: the venv's console script next to this interpreter, else `python -m mac.cli`."""
    script = Path(sys.executable).with_name("mac")
    return [str(script)] if script.exists() else [sys.executable, "-m", "mac.cli"]


def status(connect: str, run: str) -> dict | None:
    """One `mac status --json --once` summary, or None while the run cannot be reached."""
    try:
        out = subprocess.run([*mac_cmd(), "status", "--connect", connect, "--run", run, "--json", "--once"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return None
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        return None
    return json.loads(lines[-1])


def counters(summary: dict) -> dict:
    """The monotone counters of one summary (0 where a service has not reported yet)."""
    return {
        "actors": {a["id"]: a.get("env_steps", 0) for a in summary.get("actors", [])},
        "replay": summary.get("replay", {}).get("size", 0),
        "inserts": summary.get("replay", {}).get("total_inserted", 0),
        "updates": summary.get("learner", {}).get("updates", 0),
    }


def load_average() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def wait_moving(connect: str, run: str, actors: int, timeout: float, min_updates: int | None = None) -> dict:
    deadline = time.monotonic() + timeout
    previous, first_updates, last = None, None, None
    while time.monotonic() < deadline:
        summary = status(connect, run)
        if summary is None:
            time.sleep(2)
            continue
        last = summary
        now = counters(summary)
        if first_updates is None and summary.get("learner"):
            first_updates = now["updates"]
            if min_updates is not None and first_updates < min_updates:
                raise SystemExit(f"the learner came back with {first_updates} updates, fewer than the "
                                 f"{min_updates} it had before the stop: it did not resume")
        if previous is not None and len(now["actors"]) >= actors:
            moving = {
                "actors": sum(now["actors"].get(i, 0) > previous["actors"].get(i, -1) for i in now["actors"]),
                "replay": now["inserts"] > previous["inserts"] or now["replay"] > previous["replay"],
                "learner": now["updates"] > previous["updates"],
            }
            if moving["actors"] >= actors and moving["replay"] and moving["learner"]:
                summary["first_learner_updates"] = first_updates
                return summary
        previous = now
        time.sleep(2)
    raise SystemExit(f"the stack at {connect} (run {run!r}) was not moving within {timeout:.0f} s; last status: "
                     f"{json.dumps(last)}")


def rates(connect: str, run: str, window: float) -> dict:
    """Env steps/s and updates/s between two looks `window` seconds apart (their own timestamps)."""
    load_before = load_average()
    a = status(connect, run)
    t_a = time.monotonic()
    time.sleep(max(0.0, window - 3.0))  # a status call itself takes about 3 s
    b = status(connect, run)
    t_b = time.monotonic()
    if a is None or b is None:
        raise SystemExit(f"lost the run {run!r} at {connect} while measuring")
    ca, cb = counters(a), counters(b)
    steps = sum(cb["actors"].get(i, 0) - ca["actors"].get(i, 0) for i in cb["actors"] if i in ca["actors"])
    return {
        "window_s": round(t_b - t_a, 1),
        "actors": len(cb["actors"]),
        "env_steps_per_s": round(steps / (t_b - t_a), 1),
        "updates_per_s": round((cb["updates"] - ca["updates"]) / (t_b - t_a), 1),
        "load_average_before": load_before,
        "load_average_after": load_average(),
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mac_up_rates(config: str, actors: int, warmup: float, window: float, timeout: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="mac-compose-bench-") as tmp:
        run, run_dir = "compose-bench", Path(tmp) / "runs"
        up = subprocess.run([*mac_cmd(), "up", "--config", config, "--actors", str(actors), "--run", run,
                             "--run-dir", str(run_dir), "--listen", endpoint, "--detach"],
                            cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        if up.returncode != 0:
            raise SystemExit(f"mac up failed:\n{up.stdout}\n{up.stderr}")
        try:
            wait_moving(endpoint, run, actors, timeout)
            time.sleep(warmup)
            return rates(endpoint, run, window)
        finally:
            subprocess.run([*mac_cmd(), "down", "--run", run, "--run-dir", str(run_dir)], cwd=ROOT,
                           capture_output=True, timeout=300)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python deploy/compose_check.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name in ("wait", "rates"):
        p = sub.add_parser(name)
        p.add_argument("--connect", required=True, help="Router endpoint, e.g. tcp/127.0.0.1:7447.")
        p.add_argument("--run", default="compose")
    w = sub.choices["wait"]
    w.add_argument("--actors", type=int, default=1)
    w.add_argument("--timeout", type=float, default=300.0)
    w.add_argument("--min-updates", type=int, default=None)
    sub.choices["rates"].add_argument("--window", type=float, default=60.0)
    m = sub.add_parser("mac-up")
    m.add_argument("--config", default=str(ROOT / "deploy" / "config" / "mac.toml"))
    m.add_argument("--actors", type=int, default=2)
    m.add_argument("--warmup", type=float, default=20.0)
    m.add_argument("--window", type=float, default=60.0)
    m.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.cmd == "wait":
        result = wait_moving(args.connect, args.run, args.actors, args.timeout, args.min_updates)
    elif args.cmd == "rates":
        result = rates(args.connect, args.run, args.window)
    else:
        result = mac_up_rates(args.config, args.actors, args.warmup, args.window, args.timeout)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
