"""What every service process shares: its Zenoh session, presence, stats, shutdown, dying with its parent.

A service's thin shell wraps its pure core like this::

    with ServiceShell("replay", "0", config, connect=[endpoint]) as shell:
        ...declare subscribers / queryables on shell.session...
        while not shell.stop.wait(0.05):
            shell.maybe_publish_stats(lambda: {...})
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from common.config import RunConfig
from common.runtime import runlock
from common.wire import bus, protocol

log = logging.getLogger(__name__)


def bus_settings(config: RunConfig, name: str) -> dict[str, Any]:
    """Session settings for identity `name` under the run's [bus] section (TLS files when secure)."""
    out: dict[str, Any] = {}
    if config.bus.max_message_size:
        out["max_message_size"] = config.bus.max_message_size
    if config.bus.secure:
        from common.wire import certs

        out["tls"] = certs.load_identity(config.cert_dir, name).tls
    return out


def control_handler(on_shutdown: Callable[[], None], on_reject: Callable[[str, Exception], None]):
    """A subscriber callback for the run's `control` key: decodes, rejects bad messages, acts on shutdown."""

    def handle(sample) -> None:
        try:
            command = protocol.decode_control(sample.payload.to_bytes())
        except protocol.ProtocolError as exc:
            on_reject("control", exc)
            return
        if command == "shutdown":
            on_shutdown()

    return handle


def signal_setter(event: threading.Event, note: Callable[[int], None] | None = None):
    """A signal handler that sets `event` (after `note(signum)`, e.g. a log line) from a short thread of its own.

    Python runs a handler in the main thread between two bytecodes, which may be inside `event.wait()` while it
    holds the event's lock (not reentrant): setting the event right there blocks the main thread on its own lock
    for good. Seen: a replay that logged "signal 15, stopping", then hung until the supervisor killed it after
    its stop timeout, its final snapshot never written. Logging from the handler has the same hazard."""

    def handler(signum, _frame) -> None:
        def work() -> None:
            if note is not None:
                note(signum)
            event.set()

        threading.Thread(target=work, name=f"signal-{signum}", daemon=True).start()

    return handler


class ServiceShell:
    """Session (client of the run's router), liveliness token, stats publisher, control channel."""

    def __init__(self, service: str, service_id: str, config: RunConfig, connect: list[str],
                 install_signals: bool = True):
        self.service = service
        self.id = service_id
        self.config = config
        self.keys = protocol.Keys(config.run)
        self.stop = threading.Event()
        self.rejected = 0  # bad messages received on any key, counted and dropped
        self._rejected_lock = threading.Lock()
        self._last_stats = 0.0
        self.session = bus.open_session(mode="client", connect=connect,
                                        **bus_settings(config, bus.identity(service, service_id)))
        self._token = self.session.liveliness().declare_token(self.keys.alive(service, service_id))
        self._stats_pub = self.session.declare_publisher(self.keys.stats(service, service_id))
        self._control = self.session.declare_subscriber(self.keys.control,
                                                        control_handler(self._on_shutdown, self.reject))
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, signal_setter(self.stop, self._on_signal))
        log.info("%s/%s connected to %s (run %s)", service, service_id, connect, config.run)

    def _on_signal(self, signum: int) -> None:
        log.info("%s/%s: signal %d, stopping", self.service, self.id, signum)

    def _on_shutdown(self) -> None:
        log.info("%s/%s: shutdown requested over the bus", self.service, self.id)
        self.stop.set()

    def reject(self, what: str, exc: Exception) -> None:
        """Count a bad message and drop it (logged at debug level: floods must not flood the log)."""
        with self._rejected_lock:
            self.rejected += 1
            n = self.rejected
        if n <= 5 or n % 1000 == 0:
            log.warning("%s/%s rejected %s message #%d: %s", self.service, self.id, what, n, exc)

    def maybe_publish_stats(self, fields: Callable[[], dict[str, Any]], force: bool = False) -> bool:
        now = time.monotonic()
        if not force and now - self._last_stats < self.config.stats_interval_s:
            return False
        self._last_stats = now
        body = {"rejected": self.rejected, "pid": os.getpid(), "time": time.time(), **fields()}
        self._stats_pub.put(protocol.encode_stats(self.service, self.id, body))
        return True

    def close(self) -> None:
        try:
            self._token.undeclare()
        except Exception:  # the session may already be closing
            pass
        self.session.close()
        log.info("%s/%s closed", self.service, self.id)

    def __enter__(self) -> ServiceShell:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TokenBuckets:
    """Token buckets by key, pure: `rate` tokens/s up to `burst`, a new key full. Callers hold their own lock.
    At most `max_keys` keys: a spray of made-up keys starts the table over rather than growing it."""

    def __init__(self, rate: float, burst: float, max_keys: int = 4096):
        self.rate, self.burst, self.max_keys = rate, burst, max_keys
        self._b: dict[str, tuple[float, float]] = {}  # key -> (tokens, at)

    def level(self, key: str, now: float) -> float:
        """The key's tokens now (refilled and stored)."""
        if key not in self._b and len(self._b) >= self.max_keys:
            self._b.clear()
        tokens, at = self._b.get(key, (self.burst, now))
        tokens = min(self.burst, tokens + (now - at) * self.rate)
        self._b[key] = (tokens, now)
        return tokens

    def spend(self, key: str, n: float) -> None:
        tokens, at = self._b[key]
        self._b[key] = (tokens - n, at)

    def take(self, key: str, n: float, now: float) -> bool:
        """Spend n tokens if the key has them."""
        if self.level(key, now) < n:
            return False
        self.spend(key, n)
        return True

    def forget(self, key: str) -> None:
        self._b.pop(key, None)


class RateMeter:
    """Events per second over the last reporting window."""

    def __init__(self):
        self.total = 0
        self._mark_total = 0
        self._mark_time = time.monotonic()
        self.rate = 0.0

    def add(self, n: int = 1) -> None:
        self.total += n

    def tick(self) -> float:
        now = time.monotonic()
        dt = now - self._mark_time
        if dt >= 0.5:
            self.rate = (self.total - self._mark_total) / dt
            self._mark_total, self._mark_time = self.total, now
        return self.rate


PARENT_ENV = "MAC_PARENT_PID"  # set by the supervisor: its pid; the service dies with it

# services that own a folder of the run (<run>/<name>/): one process each
FOLDER_SERVICES = ("replay", "learner", "evaluator")
SERVICE_LOCK = "service.lock"
SERVICE_BUSY_EXIT = 73  # (EX_CANTCREAT) another process holds the service's folder: a restart cannot help


def lock_service_folder(name: str, config: RunConfig) -> int | None:
    """Hold ``<run>/<name>/service.lock`` (flock) for this process's life, so two replays (or learners) never
    share a folder (snapshots overwriting each other, log segments deleted under the other). Another holder:
    log who, and exit with SERVICE_BUSY_EXIT before touching the folder. None for services without a folder."""
    if name not in FOLDER_SERVICES:
        return None
    folder = Path(config.path) / name
    fd = runlock.try_lock_file(folder / SERVICE_LOCK)
    if fd is None:
        pids = [p for p in runlock.file_holders(folder / SERVICE_LOCK) if p != os.getpid()]
        who = ", ".join(map(str, pids)) if pids else "unknown (not visible from here)"
        log.error("%s is in use by %s process(es) %s; not starting a second %s on it (stop that one first)",
                  folder, name, who, name)
        raise SystemExit(SERVICE_BUSY_EXIT)
    return fd


def die_with_parent() -> None:
    """Get SIGTERM when the supervisor that started this process dies (Linux parent-death signal),
    and stop at once if it is already gone: orphans of a killed supervisor never live on."""
    raw = os.environ.get(PARENT_ENV)
    if not raw:
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError) as exc:  # not Linux: the liveliness watch below still applies
        log.warning("no parent-death signal here (%s)", exc)
    if os.getppid() != int(raw):
        log.error("the supervisor (pid %s) is gone; not starting", raw)
        raise SystemExit(3)

    def watch() -> None:  # a second line of defence where prctl is unavailable
        while True:
            time.sleep(1.0)
            if os.getppid() != int(raw):
                os.kill(os.getpid(), signal.SIGTERM)
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def service_command(service: str, config_file: Path | str, connect: str, service_id: str = "0",
                    resume: bool = False) -> list[str]:
    """The argv that starts a service process (what `service_main` parses)."""
    import sys

    cmd = [sys.executable, "-m", f"services.{service}", "--config", str(config_file), "--connect", connect,
           "--id", service_id]
    return cmd + ["--resume"] if resume else cmd


def service_main(name: str, run: Callable[..., None], argv: list[str] | None = None) -> None:
    """`python -m services.<name> --config run.toml --connect tcp/127.0.0.1:7447 [--id N] [--resume]`."""
    import argparse

    from common.config import load_config

    parser = argparse.ArgumentParser(prog=f"python -m services.{name}", description=f"Run the MAC {name} service.")
    parser.add_argument("--config", required=True, help="The run's TOML config (mac up writes one per run).")
    parser.add_argument("--connect", action="append", default=[],
                        help="Zenoh endpoint of the run's router, e.g. tcp/127.0.0.1:7447 (repeatable); "
                             "default: the config's `listen`.")
    parser.add_argument("--id", default="0", help="Service id (actors: their index).")
    parser.add_argument("--resume", action="store_true", help="Restore the run's snapshot / checkpoint.")
    parser.add_argument("--log-level", default="INFO", help="Logging level.")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format=f"%(asctime)s %(levelname)s {name}/{args.id} %(name)s: %(message)s")
    die_with_parent()
    bus.init_zenoh_logging()  # Zenoh's own errors (RUST_LOG overrides the level)
    config = load_config(args.config)
    lock_service_folder(name, config)  # the descriptor stays open: the folder is this process's until it exits
    run(config, connect=args.connect or [config.listen], service_id=args.id, resume=args.resume)


class WeightsClient:
    """A variable client (Acme's `VariableClient`): holds the newest weights seen on the bus (a subscriber, and
    one query for a late joiner); `take()` hands them over once, without blocking, never an older version than
    the last taken, and at most once every `period_s` seconds (0: whenever newer weights came).

    `pull=True` (needs `period_s` > 0): no subscriber; `take()` asks the learner's queryable once a period and
    hands over the reply at the first call after it came, so the bus carries one weights message per actor a
    period instead of every broadcast to every actor (the learner limits each querier to
    `learner.weights_queries_per_s`; a refused query is asked again a period later)."""

    def __init__(self, shell: ServiceShell, expected_shapes: dict, period_s: float = 0.0, pull: bool = False):
        if pull and period_s <= 0:
            raise ValueError("a pulling weights client needs period_s > 0")
        self.shell = shell
        self.expected = expected_shapes
        self.period_s = float(period_s)
        self.pull = bool(pull)
        self._taken_at = -float("inf")
        self._lock = threading.Lock()
        self._latest: tuple[int, dict] | None = None
        self.version = 0
        self.queries = 0  # weights queries sent (the first, and every period's when pulling)
        self._sub = None if self.pull else shell.session.declare_subscriber(shell.keys.weights, self._on_sample)
        # queries that carry this session's id: the learner's per-querier limit counts each actor apart
        self._querier = bus.SourcedQuerier(shell.session, shell.keys.weights)
        self._ask(time.monotonic())

    def _ask(self, now: float) -> None:
        self._asked_at = now
        self.queries += 1
        self._querier.get(zenoh.handlers.Callback(self._on_reply))

    def _offer(self, payload: bytes) -> None:
        try:
            version, tensors = protocol.decode_weights(payload, self.expected)
        except protocol.ProtocolError as exc:
            self.shell.reject("weights", exc)
            return
        with self._lock:
            if self._latest is None or version > self._latest[0]:
                self._latest = (version, tensors)

    def _on_sample(self, sample) -> None:
        self._offer(sample.payload.to_bytes())

    def _on_reply(self, reply) -> None:
        if reply.ok is not None:
            self._offer(reply.ok.payload.to_bytes())

    def take(self, now: float | None = None) -> tuple[int, dict] | None:
        now = time.monotonic() if now is None else now
        if now - self._taken_at < self.period_s:
            return None
        with self._lock:
            latest, self._latest = self._latest, None
        if self.pull and latest is None and now - self._asked_at >= self.period_s:
            self._ask(now)  # its reply is taken by a later call
        if latest is None or latest[0] < self.version or (latest[0] == self.version and self.version > 0):
            return None
        self.version = latest[0]
        self._taken_at = now
        return latest
