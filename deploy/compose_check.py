"""Checks of a running MAC stack through `mac status --json --once`, for deploy/compose-test.sh.

    python deploy/compose_check.py wait   --connect tls/127.0.0.1:17447 --certs CERTS --actors 2 [--min-updates N]
    python deploy/compose_check.py rates  --connect tls/127.0.0.1:17447 --certs CERTS --window 60
    python deploy/compose_check.py locked --connect tls/127.0.0.1:17447 --certs CERTS --actor-id 0
    python deploy/compose_check.py mac-up --config deploy/config/mac.toml --actors 2 --warmup 20 --window 60

`wait` returns once every service is moving: N actors whose env steps grow, a replay whose size grows and a learner
whose update count grows, between two looks; with --min-updates the learner's first count must be at least N
(a resumed run). It prints the last summary as one JSON line. `rates` prints env steps/s (all actors) and learner
updates/s over one window, with the load average. `locked` checks that the bus is locked (plain TCP refused, an
actor's certificate cannot stop or steer the run, nor file stats as the replay). `mac-up` starts
`mac up --actors N --secure --detach` on a free loopback port with the same run config, waits and measures
the same way, then stops it with `mac down`. CERTS: the stack's certificates (`mac certs`); status connects as
their operator identity.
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
FORGED_INSERTS = 10**15  # what `locked` files as the replay's total_inserted from an actor's certificate


def mac_cmd() -> list[str]:
    """The host's `mac` CLI: the venv's console script next to this interpreter, else `python -m mac.cli`."""
    script = Path(sys.executable).with_name("mac")
    return [str(script)] if script.exists() else [sys.executable, "-m", "mac.cli"]


def status(connect: str, run: str, certs: str | None = None) -> dict | None:
    """One `mac status --json --once` summary (as the operator identity in `certs` on a locked bus), or None
    while the run cannot be reached."""
    extra = ["--certs", certs] if certs else []
    try:
        out = subprocess.run([*mac_cmd(), "status", "--connect", connect, "--run", run, "--json", "--once", *extra],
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


def wait_moving(connect: str, run: str, actors: int, timeout: float, min_updates: int | None = None,
                certs: str | None = None) -> dict:
    deadline = time.monotonic() + timeout
    previous, first_updates, last = None, None, None
    while time.monotonic() < deadline:
        summary = status(connect, run, certs)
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


def rates(connect: str, run: str, window: float, certs: str | None = None) -> dict:
    """Env steps/s and updates/s between two looks `window` seconds apart (their own timestamps)."""
    load_before = load_average()
    a = status(connect, run, certs)
    t_a = time.monotonic()
    time.sleep(max(0.0, window - 3.0))  # a status call itself takes about 3 s
    b = status(connect, run, certs)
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


def locked(connect: str, run: str, certs: str, actor_id: str) -> dict:
    """The stack's bus is locked: plain TCP to its port gets no session; with an actor's certificate, puts on
    `control`, `weights` and another actor's transitions change nothing (the run keeps moving, no service
    restarts), and stats filed on its own key as the replay's are not believed. Raises SystemExit naming what
    got through."""
    sys.path.insert(0, str(ROOT))
    import zenoh

    from common.wire import bus, protocol
    from common.wire import certs as certs_lib

    host_port = connect.split("/", 1)[1]
    try:
        with bus.open_session(mode="client", connect=[f"tcp/{host_port}"]):
            raise SystemExit(f"a plain-TCP client got a session at tcp/{host_port}")
    except zenoh.ZError:
        pass
    before = status(connect, run, certs)
    if before is None:
        raise SystemExit(f"no status from {connect} as the operator")
    keys = protocol.Keys(run)
    tls = certs_lib.load_identity(certs, bus.identity("actor", actor_id)).tls
    with bus.open_session(mode="client", connect=[connect], tls=tls) as session:
        other = str(int(actor_id) + 1000)
        # its own stats key, filed as the replay's: counted and dropped by every reader (common.stats)
        forged_stats = protocol.encode_stats("replay", "0", {"total_inserted": FORGED_INSERTS, "size": FORGED_INSERTS})
        for key, payload in ((keys.control, protocol.encode_control("shutdown")),
                             (keys.weights, b"\x00" * 64), (keys.transitions(other), b"\x00" * 64),
                             (keys.stats("actor", actor_id), forged_stats)):
            session.put(key, payload)
    time.sleep(5.0)
    after = wait_moving(connect, run, len(before["actors"]), 60.0, certs=certs)
    # A restarted process starts its counters again (actors from 0, the learner from its last checkpoint).
    was, now = counters(before), counters(after)
    went_back = [k for k in ("inserts", "updates") if now[k] < was[k]]
    went_back += [f"actor {i}" for i, steps in was["actors"].items() if now["actors"].get(i, 0) < steps]
    if went_back:
        raise SystemExit(f"counters went back after the actor's puts (a service restarted): {went_back}")
    if other in {a["id"] for a in after["actors"]}:
        raise SystemExit(f"actor {other} appeared from another actor's certificate")
    if now["inserts"] >= FORGED_INSERTS:
        raise SystemExit(f"the replay's stats show the actor's forged total_inserted {now['inserts']}")
    return {"plain_tcp": "refused", "actor_puts": "no effect", "updates": [was["updates"], now["updates"]],
            "inserts": [was["inserts"], now["inserts"]]}


def mac_up_rates(config: str, actors: int, warmup: float, window: float, timeout: float) -> dict:
    # The same locked bus as the stack's: mutual TLS with certificates made in the run folder (mac up --secure).
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="mac-compose-bench-") as tmp:
        run, run_dir = "compose-bench", Path(tmp) / "runs"
        up = subprocess.run([*mac_cmd(), "up", "--config", config, "--actors", str(actors), "--run", run,
                             "--run-dir", str(run_dir), "--listen", endpoint, "--secure", "--detach"],
                            cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        if up.returncode != 0:
            raise SystemExit(f"mac up failed:\n{up.stdout}\n{up.stderr}")
        try:
            certs = str(run_dir / run / "certs")
            wait_moving(endpoint, run, actors, timeout, certs=certs)
            time.sleep(warmup)
            return rates(endpoint, run, window, certs)
        finally:
            subprocess.run([*mac_cmd(), "down", "--run", run, "--run-dir", str(run_dir)], cwd=ROOT,
                           capture_output=True, timeout=300)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python deploy/compose_check.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    for name in ("wait", "rates", "locked"):
        p = sub.add_parser(name)
        p.add_argument("--connect", required=True, help="Router endpoint, e.g. tcp/127.0.0.1:7447.")
        p.add_argument("--run", default="compose")
        p.add_argument("--certs", default=None, help="The stack's certificates (mac certs): status as operator.")
    w = sub.choices["wait"]
    w.add_argument("--actors", type=int, default=1)
    w.add_argument("--timeout", type=float, default=300.0)
    w.add_argument("--min-updates", type=int, default=None)
    sub.choices["rates"].add_argument("--window", type=float, default=60.0)
    sub.choices["locked"].add_argument("--actor-id", default="0", help="The actor identity to try the keys with.")
    m = sub.add_parser("mac-up")
    m.add_argument("--config", default=str(ROOT / "deploy" / "config" / "mac.toml"))
    m.add_argument("--actors", type=int, default=2)
    m.add_argument("--warmup", type=float, default=20.0)
    m.add_argument("--window", type=float, default=60.0)
    m.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if args.cmd == "wait":
        result = wait_moving(args.connect, args.run, args.actors, args.timeout, args.min_updates, args.certs)
    elif args.cmd == "rates":
        result = rates(args.connect, args.run, args.window, args.certs)
    elif args.cmd == "locked":
        result = locked(args.connect, args.run, args.certs, args.actor_id)
    else:
        result = mac_up_rates(args.config, args.actors, args.warmup, args.window, args.timeout)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
