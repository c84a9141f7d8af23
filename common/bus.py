"""Zenoh sessions from explicit settings, and waits on discovery conditions.

Defaults touch loopback only: multicast scouting is off, nothing listens unless told, and endpoints
are explicit (``tcp/127.0.0.1:7447``). A star (one router, services as clients) is the robust layout;
peers that share a listener find each other through gossip, which can be turned off.

Typical use::

    with open_session(mode="peer", listen=[free_tcp_endpoint()]) as session:
        wait_for_queryable(session, keys.replay_sample, timeout_s=5.0)
        replies = session.get(keys.replay_sample, payload=..., timeout=1.0)
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")
_WILDCARD_HOSTS = ("0.0.0.0", "[::]")
_log_initialised = False


def init_zenoh_logging(level: str = "error") -> None:
    """Turn on Zenoh's own (Rust) log output; ``RUST_LOG`` wins over ``level`` when set.

    zenoh-python 1.10 prints these records to stdout itself; it offers no bridge into Python's
    ``logging``, so our services log their own bus events through ``logging`` instead.
    """
    global _log_initialised
    if not _log_initialised:
        zenoh.init_log_from_env_or(level)
        _log_initialised = True


def _check_endpoints(what: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        raise ValueError(f"{what}: expected a list of endpoints, got the string {endpoints!r}")
    out = []
    for e in endpoints:
        if not isinstance(e, str) or not _ENDPOINT_RE.fullmatch(e):
            raise ValueError(f"{what}: expected endpoints like 'tcp/127.0.0.1:7447', got {e!r}")
        if any(h in e for h in _WILDCARD_HOSTS):
            log.warning("%s endpoint %s binds every interface; loopback is the default", what, e)
        out.append(e)
    return out


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast: bool = False,
    gossip: bool = True,
    overrides: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off unless asked for.

    ``overrides`` maps config paths (``"transport/shared_memory/enabled"``) to JSON values and is
    applied last.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    listen_eps = _check_endpoints("listen", listen)
    connect_eps = _check_endpoints("connect", connect)
    if mode == "client" and not connect_eps:
        raise ValueError("client mode needs at least one connect endpoint (multicast discovery is off)")
    if mode == "router" and not listen_eps:
        raise ValueError("router mode needs at least one listen endpoint, e.g. 'tcp/127.0.0.1:7447'")
    config = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        # An explicit list replaces Zenoh's default of listening on tcp/[::] (every interface).
        "listen/endpoints": listen_eps,
        "connect/endpoints": connect_eps,
        "scouting/multicast/enabled": bool(multicast),
        "scouting/gossip/enabled": bool(gossip),
    }
    settings.update(overrides or {})
    for path, value in settings.items():
        try:
            config.insert_json5(path, json.dumps(value))
        except Exception as exc:  # zenoh raises ZError with the path's complaint
            raise ValueError(f"zenoh config {path}={value!r} rejected: {exc}") from exc
    return config


def open_session(mode: str = "peer", **settings: Any) -> zenoh.Session:
    """Open a session from :func:`zenoh_config` settings. Close it (or use ``with``) when done."""
    config = zenoh_config(mode, **settings)
    session = zenoh.open(config)
    log.info("zenoh session %s open: mode=%s listen=%s connect=%s", session.zid(), mode,
             list(settings.get("listen", ())), list(settings.get("connect", ())))
    return session


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` on a port that was free a moment ago (for tests and local runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def _wait_matching(entity: Any, what: str, key_expr: str, timeout_s: float) -> None:
    """Wait until a publisher/querier reports a match; event-driven, no polling."""
    matched = threading.Event()

    def on_status(status: zenoh.MatchingStatus) -> None:  # runs on a Zenoh thread: never block
        if status.matching:
            matched.set()

    listener = entity.declare_matching_listener(on_status)
    try:
        status = entity.matching_status  # a MatchingStatus in 1.10 (the stub says bool)
        if not (getattr(status, "matching", status) or matched.wait(timeout_s)):
            raise TimeoutError(f"no {what} matching {key_expr!r} appeared within {timeout_s:.1f} s")
    finally:
        listener.undeclare()


def wait_matched(publisher: Any, key_expr: str, timeout_s: float = 30.0) -> None:
    """Wait until `publisher` has a matching subscriber: a put sent before the router knows the
    subscriber is dropped silently."""
    _wait_matching(publisher, "subscriber", key_expr, timeout_s)


def _wait_declared(declare, what: str, key_expr: str, timeout_s: float) -> None:
    entity = declare(key_expr)
    try:
        _wait_matching(entity, what, key_expr, timeout_s)
    finally:
        entity.undeclare()


def wait_for_queryable(session: zenoh.Session, key_expr: str, timeout_s: float = 10.0) -> None:
    """Block until a queryable matching ``key_expr`` is reachable; raises TimeoutError."""
    _wait_declared(session.declare_querier, "queryable", key_expr, timeout_s)


def wait_for_subscriber(session: zenoh.Session, key_expr: str, timeout_s: float = 10.0) -> None:
    """Block until a subscriber matching ``key_expr`` is reachable; raises TimeoutError."""
    _wait_declared(session.declare_publisher, "subscriber", key_expr, timeout_s)


def wait_for_liveliness(session: zenoh.Session, key_expr: str, timeout_s: float = 10.0) -> str:
    """Block until a liveliness token matching ``key_expr`` exists; returns its key. TimeoutError if not."""
    found: list[str] = []
    alive = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: only record and signal
        if sample.kind == zenoh.SampleKind.PUT and not alive.is_set():
            found.append(str(sample.key_expr))
            alive.set()

    # history=True reports tokens that already exist, so there is no check-then-subscribe race.
    subscriber = session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
    try:
        if not alive.wait(timeout_s):
            raise TimeoutError(f"no liveliness token matching {key_expr!r} within {timeout_s:.1f} s")
    finally:
        subscriber.undeclare()
    return found[0]
