"""The latest stats of a run's services, as a bounded board, and reading their values safely.

Stats come from other processes: every value read to compute with goes through :func:`number`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

from common.wire import protocol


def number(fields: dict, key: str, default: float = 0.0) -> float:
    """A stats value to compute with: ints and finite floats pass, anything else (a str, None, a bool,
    NaN) gives ``default``. Stats come from other processes: read them through this."""
    x = fields.get(key)
    if type(x) is int or (type(x) is float and math.isfinite(x)):
        return x
    return default


def decode_keyed(keys: protocol.Keys, key_expr: object, payload: bytes) -> protocol.Stats:
    """A stats message as its key says who sent it: ``(service, id)`` come from ``stats/<service>/<id>``
    (``keys.service_and_id``), and a payload that names anyone else raises :class:`protocol.ProtocolError`.

    On a secure bus the router lets each identity put only its own stats key, so the key is the sender;
    the payload's names are the sender's claim. Every reader of stats decodes through this."""
    service, sid = keys.service_and_id(key_expr)
    st = protocol.decode_stats(payload)
    if (st.service, st.id) != (service, sid):
        raise protocol.ProtocolError(f"stats on {str(key_expr)!r} say they are from {st.service}/{st.id}")
    return st


class StatsBoard:
    """The latest stats of every service of a run, and which services are alive (liveliness).

    Bounded: at most ``max_entries`` services and ``max_bytes`` of stats (by message size); the
    entry updated longest ago goes first, and entries silent for ``expire_s`` are dropped.
    Callbacks run on Zenoh threads and only record under a lock; readers take copies.

    Who sent a message is its key (``stats/<service>/<id>``, the key the router's access rules let
    that identity put), never its payload: a payload that names another service or id is counted in
    ``rejected`` (and passed to ``on_reject``) and dropped.
    """

    def __init__(self, session, run: str, services: str = "**", on_reject: Callable | None = None,
                 max_entries: int = 1024, max_bytes: int = 8 << 20, expire_s: float = 600.0):
        import zenoh

        self.keys = protocol.Keys(run)
        self._lock = threading.Lock()
        self._latest: OrderedDict[tuple[str, str], dict] = OrderedDict()
        self._sizes: dict[tuple[str, str], tuple[int, float]] = {}
        self._bytes = 0
        self.max_entries, self.max_bytes, self.expire_s = max_entries, max_bytes, expire_s
        self.evicted = 0
        self.rejected = 0  # malformed stats, or stats whose payload names another sender than the key
        self._alive: set[str] = set()
        self._on_reject = on_reject
        self._put = zenoh.SampleKind.PUT
        key = self.keys.stats_all if services == "**" else self.keys.stats(services, "*")
        self._sub = session.declare_subscriber(key, self._on_stats)
        self._alive_sub = session.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True)

    def _on_stats(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            st = decode_keyed(self.keys, sample.key_expr, payload)
        except protocol.ProtocolError as exc:
            with self._lock:
                self.rejected += 1
            if self._on_reject is not None:
                self._on_reject("stats", exc)
            return
        key, now = (st.service, st.id), time.monotonic()
        with self._lock:
            if key in self._latest:
                self._bytes -= self._sizes[key][0]
            self._latest[key] = st.fields
            self._latest.move_to_end(key)
            self._sizes[key] = (len(payload), now)
            self._bytes += len(payload)
            while self._latest and (len(self._latest) > self.max_entries or self._bytes > self.max_bytes
                                    or now - self._sizes[next(iter(self._latest))][1] > self.expire_s):
                old, _ = self._latest.popitem(last=False)
                self._bytes -= self._sizes.pop(old)[0]
                self.evicted += 1

    def size(self) -> tuple[int, int]:
        """(entries, bytes) held now."""
        with self._lock:
            return len(self._latest), self._bytes

    def _on_alive(self, sample) -> None:
        try:
            service, sid = self.keys.service_and_id(str(sample.key_expr))
        except protocol.ProtocolError:
            return
        with self._lock:
            if sample.kind == self._put:
                self._alive.add(f"{service}/{sid}")
            else:
                self._alive.discard(f"{service}/{sid}")

    def latest(self) -> dict[tuple[str, str], dict]:
        with self._lock:
            return dict(self._latest)

    def get(self, service: str, sid: str = "0") -> dict:
        with self._lock:
            return self._latest.get((service, sid), {})

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def close(self) -> None:
        self._sub.undeclare()
        self._alive_sub.undeclare()
