"""Zenoh sessions from explicit settings, and waits on discovery conditions.

Defaults touch loopback only: multicast scouting is off, nothing listens unless told, and endpoints
are explicit (``tcp/127.0.0.1:7447``, or ``unixsock-stream/<path>``: :func:`unix_endpoint`, what
`mac up` listens on by default). A star (one router, services as clients) is the robust layout;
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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common.wire.protocol import Keys

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
ROUTER_MAX_SESSIONS = 4096  # client sessions a router takes at once (benchmarks.capacity's ladder goes to 1 024)
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")
_WILDCARD_HOSTS = ("0.0.0.0", "[::]")
_log_initialised = False


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one bus identity for mutual TLS: the CA that signs every identity, and this one's
    certificate and private key (``common.wire.certs.load_identity(dir, name).tls`` gives them)."""

    ca: str
    cert: str
    key: str

    def check(self) -> TlsFiles:
        missing = [f"{what}={path}" for what, path in (("ca", self.ca), ("cert", self.cert), ("key", self.key))
                   if not Path(path).is_file()]
        if missing:
            raise ValueError(f"tls: missing file(s) {', '.join(missing)} (make them with `mac certs`)")
        return self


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
    tls: TlsFiles | None = None,
    max_message_size: int | None = None,
    access_control: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off unless asked for.

    ``tls`` turns on mutual TLS: every endpoint must be ``tls/...``, only the TLS link protocol is
    enabled, this identity's certificate is presented both when listening and when connecting, and
    the peer must present one signed by ``tls.ca`` (``enable_mtls`` on both sides). A router gets
    ``access_control`` (:func:`acl_config`), which names identities by certificate common name.
    ``max_message_size`` bounds what a link accepts (``transport/link/rx/max_message_size``; Zenoh's
    default is 1 GiB). ``overrides`` maps config paths (``"transport/shared_memory/enabled"``) to JSON
    values and is applied last.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    listen_eps = _check_endpoints("listen", listen)
    connect_eps = _check_endpoints("connect", connect)
    if mode == "client" and not connect_eps:
        raise ValueError("client mode needs at least one connect endpoint (multicast discovery is off)")
    if mode == "router" and not listen_eps:
        raise ValueError("router mode needs at least one listen endpoint, e.g. 'tcp/127.0.0.1:7447'")
    if tls is not None:
        if not isinstance(tls, TlsFiles):
            raise ValueError(f"tls: expected a TlsFiles, got {type(tls).__name__}")
        plain = [e for e in (*listen_eps, *connect_eps) if not e.startswith("tls/")]
        if plain:
            raise ValueError(f"tls: a secure session takes tls/ endpoints only, got {plain}")
        tls.check()
    if max_message_size is not None and (isinstance(max_message_size, bool) or not isinstance(max_message_size, int)
                                         or max_message_size < 1024):
        raise ValueError(f"max_message_size: expected an int >= 1024 bytes, got {max_message_size!r}")
    if access_control is not None and tls is None:
        log.warning("access_control without tls: no peer has a certificate name, so only rules for "
                    "subjects without cert_common_names can ever match")
    config = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        # An explicit list replaces Zenoh's default of listening on tcp/[::] (every interface).
        "listen/endpoints": listen_eps,
        "connect/endpoints": connect_eps,
        "scouting/multicast/enabled": bool(multicast),
        "scouting/gossip/enabled": bool(gossip),
        # Zenoh's shared-memory transport is on by default, and its handshake takes a counter from a fixed segment
        # for every session: a router refused its 352nd client session on this machine ("No available SHM
        # counters"). MAC puts bytes, never shared-memory buffers, so it is off on every session.
        "transport/shared_memory/enabled": False,
    }
    if mode == "router":  # Zenoh's default is 1 000: fewer than the replay's actors (replay.max_actors) + services
        settings["transport/unicast/max_sessions"] = ROUTER_MAX_SESSIONS
    if tls is not None:
        settings.update({
            "transport/link/protocols": ["tls"],
            "transport/link/tls/root_ca_certificate": str(tls.ca),
            "transport/link/tls/listen_certificate": str(tls.cert),
            "transport/link/tls/listen_private_key": str(tls.key),
            "transport/link/tls/connect_certificate": str(tls.cert),
            "transport/link/tls/connect_private_key": str(tls.key),
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/verify_name_on_connect": True,
        })
    if max_message_size is not None:
        settings["transport/link/rx/max_message_size"] = int(max_message_size)
    if access_control is not None:
        settings["access_control"] = dict(access_control)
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
    log.info("zenoh session %s open: mode=%s listen=%s connect=%s%s", session.zid(), mode,
             list(settings.get("listen", ())), list(settings.get("connect", ())),
             " (mutual TLS" + (", access control)" if settings.get("access_control") else ")")
             if settings.get("tls") else "")
    return session


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` on a port that was free a moment ago (for tests and local runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


UNIX_PREFIX = "unixsock-stream/"
_SUN_PATH_MAX = 107  # bytes of a Unix socket's path (sockaddr_un.sun_path, less its NUL)


def unix_endpoint(path: str | Path) -> str:
    """``unixsock-stream/<absolute path>``: a Zenoh endpoint only processes that may enter the socket's folder
    (and write the socket) can open. ValueError when the path is too long for a Unix socket."""
    absolute = Path(path).absolute()
    if len(str(absolute).encode()) > _SUN_PATH_MAX:
        raise ValueError(f"{absolute}: too long for a Unix socket ({len(str(absolute).encode())} bytes, at most "
                         f"{_SUN_PATH_MAX}); use a shorter run folder or an explicit --listen tcp/127.0.0.1:PORT")
    return UNIX_PREFIX + str(absolute)


def private_socket_dir(endpoint: str) -> None:
    """For a ``unixsock-stream/`` endpoint about to be listened on: its folder exists with mode 0700 (only
    this user may reach the socket). Other endpoints: nothing."""
    if not endpoint.startswith(UNIX_PREFIX):
        return
    folder = Path(endpoint.removeprefix(UNIX_PREFIX)).parent
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    folder.chmod(0o700)


def free_tls_endpoint(host: str = "127.0.0.1") -> str:
    """``tls/<host>:<port>`` on a port that was free a moment ago (TLS runs over TCP)."""
    return "tls/" + free_tcp_endpoint(host).removeprefix("tcp/")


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


class SourcedQuerier:
    """Queries of one key whose every query carries this session's id (Zenoh source info, numbered), so that a
    queryable can tell its queriers apart: the learner's per-querier limit on weights queries. A plain
    `session.get` sends none in Zenoh 1.10, and every such querier reads as one "anonymous" one."""

    def __init__(self, session: zenoh.Session, key_expr: str, timeout_s: float = 5.0):
        self._querier = session.declare_querier(key_expr, timeout=timeout_s)
        self._sn = 0

    def get(self, handler: Any) -> None:
        """One query; replies go to `handler` (a zenoh handler, e.g. `zenoh.handlers.Callback`)."""
        self._sn += 1
        self._querier.get(handler=handler, source_info=zenoh.SourceInfo(self._querier.id, self._sn))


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


# ------------------------------------------------------------------------------------ access control
#
# Zenoh's access control runs in the router, on each client's link: "ingress" is what the client sends
# the router, "egress" what the router sends the client. A message passes when a rule of the client's
# subject (its certificate's common name) allows that flow and message kind on a key expression that
# *includes* the message's key expression (a subscriber declared on `transitions/*` needs a rule on
# `transitions/*` or wider, not on `transitions/0`). Default deny. The router's own in-process session
# (the supervisor's) has no link, so no rule applies to it.
#
# One role of a session on a key expression needs these (flow, message) pairs:
_ROLES: dict[str, tuple[tuple[str, str], ...]] = {
    # put, and learn that a subscriber exists (a client's publisher sends only when it knows of one,
    # and matching status is how our services wait for their readers)
    "put": (("ingress", "put"), ("egress", "declare_subscriber")),
    "subscribe": (("ingress", "declare_subscriber"), ("egress", "put")),
    "query": (("ingress", "query"), ("egress", "reply"), ("egress", "declare_queryable")),
    "serve": (("ingress", "declare_queryable"), ("egress", "query"), ("ingress", "reply")),
    "token": (("ingress", "liveliness_token"),),
    "watch": (("ingress", "declare_liveliness_subscriber"), ("ingress", "liveliness_query"),
              ("egress", "liveliness_token")),
}


def identity(service: str, service_id: str | int) -> str:
    """The name a service presents on a secure bus: its certificate's common name and its ACL subject
    (``actor-<id>`` for actor ``<id>``, the service's own name for the others)."""
    return f"actor-{service_id}" if service == "actor" else service


def _grants(run: str, actors: Iterable[str]) -> dict[str, list[tuple[str, str, str]]]:
    """identity -> [(role, key expression the role acts on, key expression of its counterpart)].

    The counterpart is what the router announces back: the subscriber expression a publisher learns
    of (`stats/**` for a stats put), the queryable a querier learns of.
    """
    k = Keys(run)
    stats_readers = k.stats_all  # supervisor and operator (stats/**), learner (stats/actor/*)
    control_reader = ("subscribe", k.control, k.control)

    def service(name: str, sid: str) -> list[tuple[str, str, str]]:
        return [("put", k.stats(name, sid), stats_readers),
                ("token", k.alive(name, sid), k.alive(name, sid)),
                control_reader]

    grants: dict[str, list[tuple[str, str, str]]] = {
        "router": [],  # hosts the supervisor's session in-process: its own face passes no ACL
        "replay": [
            ("subscribe", k.transitions_all, k.transitions_all),
            ("serve", k.replay_sample, k.replay_sample),
            ("put", k.flow, k.flow),
            *service("replay", "*"),
        ],
        "learner": [
            ("query", k.replay_sample, k.replay_sample),
            ("put", k.weights, k.weights),
            ("serve", k.weights, k.weights),
            ("subscribe", k.stats("actor", "*"), k.stats("actor", "*")),
            ("watch", k.alive_all, k.alive_all),  # StatsBoard watches every service's token
            ("subscribe", k.evaluation, k.evaluation),  # the evaluator's results: best.pt
            *service("learner", "*"),
        ],
        "evaluator": [
            ("subscribe", k.weights, k.weights),
            ("query", k.weights, k.weights),
            ("put", k.evaluation, k.evaluation),
            ("subscribe", k.stats("replay", "*"), k.stats("replay", "*")),  # env steps of the run
            ("watch", k.alive_all, k.alive_all),
            *service("evaluator", "*"),
        ],
        "operator": [
            ("put", k.control, k.control),
            ("subscribe", k.stats_all, k.stats_all),
            ("watch", k.alive_all, k.alive_all),
        ],
    }
    for a in actors:
        grants[identity("actor", a)] = [
            ("put", k.transitions(a), k.transitions_all),
            ("subscribe", k.weights, k.weights),
            ("query", k.weights, k.weights),
            ("subscribe", k.flow, k.flow),
            *service("actor", a),
        ]
    return grants


def _check_acl_names(run: str, actors: Iterable[str | int]) -> list[str]:
    ids = [str(a) for a in actors]
    for what, value in (("run", run), *(("actor id", a) for a in ids)):
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", value):
            raise ValueError(f"{what} must match [A-Za-z0-9_-]+, got {value!r}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"actor ids repeat: {ids}")
    return ids


def _acl_entries(run: str, actors: Iterable[str | int]) -> dict[str, dict[tuple[str, str], set[str]]]:
    """identity -> {(flow, key expression): message kinds}."""
    out: dict[str, dict[tuple[str, str], set[str]]] = {}
    for ident, grants in _grants(run, _check_acl_names(run, actors)).items():
        entries = out.setdefault(ident, {})
        for role, key, counterpart in grants:
            for flow, message in _ROLES[role]:
                # what the router announces back (declarations) is keyed by the counterpart's expression
                on = counterpart if flow == "egress" and message.startswith("declare_") else key
                entries.setdefault((flow, on), set()).add(message)
    return out


_MESSAGE_ORDER = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                  "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def acl_config(run: str, actors: Iterable[str | int]) -> dict[str, Any]:
    """The router's ``access_control`` section for run ``run`` with actors ``actors`` (ids, e.g. ``["0", "1"]``).

    Default deny; one subject per identity (certificate common name ``router``, ``replay``, ``learner``,
    ``operator``, ``actor-<id>``) and one rule per (identity, flow, key expression). Pass it to the
    router's session: ``open_session(mode="router", tls=..., access_control=acl_config(run, ids))``.
    """
    rules, subjects, policies = [], [], []
    for ident, entries in _acl_entries(run, actors).items():
        subjects.append({"id": ident, "cert_common_names": [ident]})
        ids = []
        for n, ((flow, key), messages) in enumerate(sorted(entries.items())):
            rule_id = f"{ident}-{n}"
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                          "messages": [m for m in _MESSAGE_ORDER if m in messages], "key_exprs": [key]})
            ids.append(rule_id)
        if ids:
            policies.append({"id": ident, "rules": ids, "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_table(run: str, actors: Iterable[str | int]) -> list[tuple[str, str, str, tuple[str, ...]]]:
    """Every (key expression, identity, flow, message kinds) the ACL allows, sorted by key: the
    readable form of :func:`acl_config` ("ingress" = the identity sends it, "egress" = it receives it)."""
    rows = [(key, ident, flow, tuple(m for m in _MESSAGE_ORDER if m in messages))
            for ident, entries in _acl_entries(run, actors).items()
            for (flow, key), messages in entries.items()]
    return sorted(rows)
