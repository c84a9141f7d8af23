"""The process supervisor behind `mac up`: a Zenoh router, the services as child processes, restarts.

Layout of a run (one function lays out the whole distributed program)::

    router session (this process) <- replay, learner, actor 0..N-1 (child processes, Zenoh clients)

Children are started with `python -m services.<name>` (spawned, so each opens its own session after
it starts). They hold the run's lock (`common.runtime.runlock`) and die with the supervisor (a parent-death
signal), so a run never forks. A child that exits while the run is up is restarted with exponential
backoff, the restart logged and counted; more than `max_restarts` within `restart_window_s` marks
it failed and the run stops cleanly (`failed`). Stopping goes actors -> learner (final checkpoint)
-> replay (final snapshot), each with SIGTERM, then SIGKILL after `stop_timeout_s`.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.config import RunConfig, RunPaths
from common.persist import EXIT_CONFIG, atomic_write
from common.runtime import runlock
from common.service import PARENT_ENV, SERVICE_BUSY_EXIT, bus_settings, control_handler, service_command
from common.stats import StatsBoard, number
from common.wire import bus, protocol

# Exit codes that say a restart cannot help: the run fails at once instead of crash-looping.
FATAL_EXITS = {SERVICE_BUSY_EXIT: "its folder is in use by another process (a second replay or learner on it)",
               EXIT_CONFIG: "its saved state does not fit this config (another capacity, obs_dim or net)"}

log = logging.getLogger("common.runtime.supervisor")


@dataclass
class Child:
    service: str
    id: str
    proc: subprocess.Popen | None = None
    restarts: int = 0
    backoff_s: float = 0.0
    restart_at: float = 0.0
    started_at: float = 0.0
    last_exit: int | None = None
    log_path: Path | None = None
    history: list = field(default_factory=list)
    recent: list = field(default_factory=list)  # monotonic times of restarts inside the window

    @property
    def name(self) -> str:
        return f"{self.service}/{self.id}"

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None


def default_layout(config: RunConfig) -> list[tuple[str, str]]:
    """The services of a whole run: replay, learner, N actors and, with `[evaluator] enabled`, the evaluator."""
    layout = [("replay", "0"), ("learner", "0")] + [("actor", str(i)) for i in range(config.actors)]
    return layout + ([("evaluator", "0")] if config.evaluator.enabled else [])


class Supervisor:
    """Starts, watches, restarts and stops a run's services."""

    def __init__(self, config: RunConfig, config_file: Path, resume: bool,
                 layout: list[tuple[str, str]] | None = None, lock_fd: int | None = None):
        self.config = config
        self.lock_fd = lock_fd
        self.failed: str | None = None  # why the run gave up (a crash loop), None while healthy
        self.persist_errors = 0
        self.config_file = config_file
        self.resume = resume
        self.keys = protocol.Keys(config.run)
        self.run_path = config.path
        self.stop_requested = threading.Event()
        self.status = "starting"
        self.board: StatsBoard | None = None
        if layout is None:  # the whole program: replay, learner, N actors (and the evaluator)
            layout = default_layout(config)
        self.children = [Child(service, sid) for service, sid in layout]
        self.session = None

    # ------------------------------------------------------------------------------- bus side
    def open_bus(self) -> None:
        settings = bus_settings(self.config, "router")
        if self.config.bus.secure and self.config.bus.access_control:  # default deny: each identity its own keys
            actors = [c.id for c in self.children if c.service == "actor"]
            settings["access_control"] = bus.acl_config(self.config.run, actors)
        bus.private_socket_dir(self.config.listen)  # a Unix socket (mac up's default): its folder 0700
        self.session = bus.open_session(mode="router", listen=[self.config.listen], **settings)
        # Stats are filed by key (only an identity's own key passes the router's rules): a payload that
        # names another service (an actor posing as the replay with a huge total_inserted would "reach"
        # max_steps) is counted and dropped, never totalled.
        self.board = StatsBoard(self.session, self.config.run, on_reject=self._on_rejected_stats)
        # A shutdown on the bus (on a secure bus only the operator identity may send one) stops the
        # whole run cleanly instead of being taken for crashes to restart.
        self._control = self.session.declare_subscriber(self.keys.control, control_handler(
            self._on_shutdown, lambda what, exc: log.warning("rejected a %s message: %s", what, exc)))
        self._stats_pub = self.session.declare_publisher(self.keys.stats("supervisor", "0"))

    def _on_rejected_stats(self, what: str, exc: Exception) -> None:
        n = self.board.rejected if self.board is not None else 0
        if n <= 5 or n % 1000 == 0:  # floods must not flood the log
            log.warning("rejected %s message #%d: %s", what, n, exc)

    def _on_shutdown(self) -> None:
        if not self.stop_requested.is_set():
            log.info("shutdown requested over the bus; stopping the run")
            self.stop_requested.set()

    def snapshot_stats(self) -> dict[tuple[str, str], dict]:
        return self.board.latest() if self.board is not None else {}

    # --------------------------------------------------------------------------- process side
    def _spawn(self, child: Child) -> None:
        paths = RunPaths(self.run_path)
        paths.logs.mkdir(parents=True, exist_ok=True)
        child.log_path = paths.service_log(child.service, child.id)
        # Restarted learner / replay always resume from their own last checkpoint / snapshot.
        cmd = service_command(child.service, self.config_file, self.config.listen, child.id,
                              resume=self.resume or child.restarts > 0)
        # common.sim picks EGL and in-thread llvmpipe rendering; MAC_PARENT_PID: the child dies with this process.
        env = {"OMP_NUM_THREADS": "1", **os.environ, PARENT_ENV: str(os.getpid())}
        env.pop(runlock.FD_ENV, None)
        fds = (self.lock_fd,) if self.lock_fd is not None else ()
        with open(child.log_path, "ab") as fh:
            child.proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          env=env, start_new_session=True, pass_fds=fds)
        child.started_at = time.monotonic()
        log.info("started %s (pid %d)", child.name, child.proc.pid)

    def start(self) -> None:
        self.run_path.mkdir(parents=True, exist_ok=True)
        self.open_bus()
        for child in self.children:
            self._spawn(child)
        self.write_state()

    def add_child(self, service: str, sid: str) -> None:
        """Start one more service in a running layout."""
        child = Child(service, sid)
        self.children.append(child)
        self._spawn(child)

    def all_alive(self) -> bool:
        alive = self.board.alive() if self.board is not None else set()
        return all(c.name in alive for c in self.children)

    def all_up(self) -> bool:
        """Every child alive (its liveliness token) and serving: its current process has published stats. A
        service declares its token before it builds itself and publishes stats only once built, so a learner that
        cannot open its device, which holds a token for a moment before it dies, never counts as up."""
        if self.board is None or not self.all_alive():
            return False
        latest = self.board.latest()
        return all(c.proc is not None and latest.get((c.service, c.id), {}).get("pid") == c.proc.pid
                   for c in self.children)

    def check_children(self) -> None:
        """Restart children that exited while the run is up (exponential backoff); a crash loop fails the run."""
        sc = self.config.supervisor
        now = time.monotonic()
        for child in self.children:
            if self.failed:
                return
            if child.proc is not None:
                code = child.proc.poll()
                if code is None:
                    if now - child.started_at > 60.0:
                        child.backoff_s = 0.0  # healthy for a minute: forget earlier crashes
                    continue
                child.last_exit = code
                child.proc = None
                if code in FATAL_EXITS:  # a restart meets the same folder or the same file: fail at once
                    self.failed = f"{child.name} exited with code {code}: {FATAL_EXITS[code]}; see {child.log_path}"
                    log.error("giving up: %s", self.failed)
                    return
                child.backoff_s = min(max(sc.restart_backoff_s, 2 * child.backoff_s), sc.restart_backoff_max_s)
                child.restart_at = now + child.backoff_s
                log.warning("%s exited with code %s; restarting in %.1f s (restart #%d)", child.name, code,
                            child.backoff_s, child.restarts + 1)
            elif self.stop_requested.is_set():
                continue  # the run is stopping: an exit now is not a crash
            elif now >= child.restart_at:
                child.recent = [t for t in child.recent if now - t < sc.restart_window_s]
                if len(child.recent) >= sc.max_restarts:
                    self.failed = (f"{child.name} exited {len(child.recent) + 1} times within "
                                   f"{sc.restart_window_s:.0f} s (last exit code {child.last_exit}); see "
                                   f"{child.log_path}")
                    log.error("giving up: %s", self.failed)
                    return
                child.recent.append(now)
                child.restarts += 1
                child.history.append({"time": time.time(), "exit": child.last_exit})
                self._spawn(child)
                log.warning("restarted %s (restart #%d, pid %d)", child.name, child.restarts, child.pid)
                self.write_state()

    def stop(self) -> None:
        """Actors first (they flush), then the learner (checkpoint), then the replay (snapshot)."""
        self.status = "stopping"
        self.write_state()  # never raises: a full disk must not keep the children from being stopped
        timeout = self.config.supervisor.stop_timeout_s
        for group in ("evaluator", "actor", "learner", "replay"):
            members = [c for c in self.children if c.service == group and c.proc is not None]
            for c in members:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for c in members:
                try:
                    c.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.error("%s did not stop in %.0f s; killing it", c.name, timeout)
                    c.proc.kill()
                    c.proc.wait()
                c.last_exit = c.proc.returncode
                log.info("%s stopped (exit %s)", c.name, c.last_exit)
        self.status = "failed" if self.failed else "stopped"
        self.write_state()
        if self.session is not None:
            self.session.close()
            self.session = None

    def publish_stats(self) -> None:
        if self.session is None:
            return
        fields = {"status": self.status, "restarts": sum(c.restarts for c in self.children),
                  "persist_errors": self.persist_errors, "failed": self.failed or "",
                  "children": len(self.children), "alive": len(self.board.alive()), "pid": os.getpid(),
                  "stats_rejected": self.board.rejected}
        self._stats_pub.put(protocol.encode_stats("supervisor", "0", fields))

    def write_state(self) -> None:
        alive = self.board.alive() if self.board is not None else set()
        state = {
            "run": self.config.run,
            "listen": self.config.listen,
            "status": self.status,
            "failed": self.failed,
            "supervisor_pid": os.getpid(),
            "updated": time.time(),
            "services": {
                c.name: {"pid": c.pid, "restarts": c.restarts, "last_exit": c.last_exit, "restart_history": c.history,
                         "log": str(c.log_path) if c.log_path else None, "alive": c.name in alive}
                for c in self.children
            },
        }
        try:
            atomic_write(RunPaths(self.run_path).state, lambda tmp: tmp.write_text(json.dumps(state, indent=2)),
                         keep_previous=False)
        except OSError as exc:
            self.persist_errors += 1
            log.error("could not write %s (%s); persist_errors=%d", RunPaths(self.run_path).state, exc,
                      self.persist_errors)

    # --------------------------------------------------------------------------------- totals
    def totals(self) -> dict:
        """Run-level figures for the progress line (env steps count what the replay stored)."""
        stats = self.snapshot_stats()
        replay = stats.get(("replay", "0"), {})
        learner = stats.get(("learner", "0"), {})
        evaluator = stats.get(("evaluator", "0"), {})
        actors = [v for (s, _), v in stats.items() if s == "actor"]
        returns = [number(a, "mean_return", None) for a in actors]
        returns = [r for r in returns if r is not None]
        success = [number(a, "success_rate", None) for a in actors]
        success = [r for r in success if r is not None]
        return {  # every figure through `number`: a malformed stats field must not stop the run
            "env_steps": int(number(replay, "total_inserted")),
            "steps_per_s": float(sum(number(a, "steps_per_s") for a in actors)),
            "updates": int(number(learner, "updates")),
            "updates_per_s": float(number(learner, "updates_per_s")),
            "mean_return": sum(returns) / len(returns) if returns else None,
            "success_rate": sum(success) / len(success) if success else None,
            "restarts": sum(c.restarts for c in self.children),
            "heldout_success": number(evaluator, "eval_success_rate", None),
            "best_success": number(evaluator, "best_success_rate", None),
            "evaluations": int(number(evaluator, "evaluations")),
        }
