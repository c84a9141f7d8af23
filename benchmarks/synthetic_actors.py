"""Synthetic actors for the capacity bench: the actor service's bus side without its env, many per process.

    pool = ActorPool(endpoint, run, obs_dim=65, state_dim=0, publish_batch=64, processes=2)
    pool.open([f"cap{i}" for i in range(8)], transitions=True)   # 8 sessions, spread over the processes
    result = pool.drive(seconds=5.0, steps_per_s=100.0, honour_flow=True)
    pool.close()

Each synthetic actor is what a real actor is to the router and the replay: its own Zenoh session (client of the
router), a BLOCK publisher of `publish_batch`-row transition messages numbered by `protocol.Stream` (incarnation,
first row, oldest row kept), a subscriber on the replay's flow (it waits while `insert_ok` is false or while its
not-yet-durable rows fill `resend_rows`, like `services.actor.server.TransitionWriter`) and a subscriber on the
learner's `weights` (it records each arrival's version and time), or, with `pull_s` > 0 (`actor.weights_pull`),
no subscriber but a query of the learner's weights every `pull_s` seconds (each ask and its reply recorded).
The env, encoder and policy are left out:
they cost the actor's own host, not the services measured. One scheduling loop per process publishes for all
its actors at the nominal env rate (`steps_per_s` rows a second each, staggered); a put's duration is its
publish latency (BLOCK: a congested router makes it wait). Like real actors they keep what the replay has not
made durable and resend what it did not receive (a batch its admission refused leaves a gap that holds back
every later one until the resend), but they keep at most MAX_KEPT_ROWS (not the config's resend_buffer), so
that hundreds of them fit in one process; a full backlog holds an actor back as it does a real one. An actor
opened with a publisher makes its first put at once (a publisher's first put is its dearest, see `_worker`).
"""

from __future__ import annotations

import heapq
import logging
import multiprocessing as mp
import os
import secrets
import threading
import time
from collections import deque

import msgpack
import numpy as np
import zenoh

from common.agent.types import ACT_DIM
from common.wire import bus, protocol
from common.wire.protocol import TransitionBatch

log = logging.getLogger("benchmarks.synthetic_actors")

RETRY_S = 0.01  # how soon a held-back actor (flow or full backlog) looks again, as the actor service does
RESEND_AFTER_S = 2.0  # as ActorServer.RESEND_AFTER_S: resend what the replay has not received after this long
MAX_KEPT_ROWS = 1024  # rows kept for a resend per synthetic actor (about 10 s of a real actor's rows)


def synthetic_rows(n: int, obs_dim: int, state_dim: int = 0, seed: int = 0) -> TransitionBatch:
    """n plausible transition rows (within every bound the replay checks)."""
    rng = np.random.default_rng(seed)
    b = TransitionBatch.zeros(n, obs_dim, ACT_DIM, state_dim)
    b.obs[:] = rng.normal(size=b.obs.shape).clip(-3, 3)
    b.next_obs[:] = rng.normal(size=b.obs.shape).clip(-3, 3)
    b.action[:] = rng.uniform(-1, 1, b.action.shape)
    b.reward[:] = rng.normal(size=n).clip(-3, 3)
    b.episode_id[:] = np.arange(n)
    return b


class _Shared:
    """What the actors of one process share: decoded flow messages and weights versions (each payload is
    decoded once per process, not once per actor; every actor's session still receives its own copy)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.flows: dict[bytes, protocol.Flow | None] = {}
        self.versions: dict[bytes, int | None] = {}
        self.weights_bytes = 0

    def flow(self, payload: bytes) -> protocol.Flow | None:
        with self.lock:
            if payload in self.flows:
                return self.flows[payload]
        try:
            flow = protocol.decode_flow_state(payload)
        except protocol.ProtocolError as exc:
            log.warning("synthetic actors: a flow message did not decode: %s", exc)
            flow = None
        with self.lock:
            if len(self.flows) > 64:
                self.flows.clear()
            self.flows[payload] = flow
        return flow

    def version(self, payload: bytes) -> int | None:
        """The weights message's version: read from its head (the first key `encode_weights` writes), the whole
        message decoded and checked once per process and version."""
        head = payload[:32]
        with self.lock:
            if head in self.versions:
                return self.versions[head]
            self.weights_bytes = len(payload)
        try:
            version, _ = protocol.decode_weights(payload)
        except protocol.ProtocolError as exc:
            log.warning("synthetic actors: a weights message did not decode: %s", exc)
            version = None
        if version is not None and _head_version(head) == version:  # the head tells the version: cache it
            with self.lock:
                if len(self.versions) > 256:
                    self.versions.clear()
                self.versions[head] = version
        return version


def _head_version(head: bytes) -> int | None:
    """The version in a weights message's first bytes, when it is its first key (None otherwise)."""
    try:
        u = msgpack.Unpacker(raw=False)
        u.feed(head)
        u.read_map_header()
        if u.unpack() != "version":
            return None
        version = u.unpack()
        return version if type(version) is int else None
    except Exception:  # a short or odd head: fall back to decoding whole messages
        return None


class SyntheticActor:
    """One actor's session, publisher and subscribers (`transitions=False`: a weights subscriber only)."""

    def __init__(self, actor_id: str, endpoint: str, run: str, shared: _Shared, transitions: bool,
                 resend_rows: int, pull: bool = False):
        self.id = actor_id
        keys = protocol.Keys(run)
        self.shared = shared
        self.resend_rows = min(resend_rows, MAX_KEPT_ROWS)
        self.session = bus.open_session(mode="client", connect=[endpoint])
        self.incarnation = secrets.randbits(62) + 1
        self.seq = 0
        self.backlog: deque[tuple[int, int, bytes, float]] = deque()  # (first row, rows, payload, sent at)
        self.backlog_rows = 0
        self.received = 0  # the replay's received mark for this actor (from its flow messages)
        self.resent = 0
        self._last_resend = 0.0
        self.insert_ok = True
        self.arrivals: list[tuple[int, float]] = []  # (weights version, wall time)
        self.asks: list[list] = []  # pulling: [asked at, answered at or None] (wall times)
        # pulling: queries that carry this session's id, as the actor's WeightsClient sends them
        self._querier = bus.SourcedQuerier(self.session, keys.weights) if pull else None
        self._lock = threading.Lock()
        self._weights = None if pull else self.session.declare_subscriber(keys.weights, zenoh.handlers.Callback(
            self._on_weights, indirect=False))
        self.pub = None
        if transitions:
            self._flow = self.session.declare_subscriber(keys.flow, zenoh.handlers.Callback(
                self._on_flow, indirect=False))
            key = keys.transitions(actor_id)
            self.pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            bus.wait_matched(self.pub, key)  # a put before the router knows the replay is dropped

    def _on_weights(self, sample) -> None:
        t = time.time()
        version = self.shared.version(sample.payload.to_bytes())
        if version is not None:
            with self._lock:
                self.arrivals.append((version, t))

    def ask(self) -> None:
        """Pulling: one query of the learner's weights; its reply is an arrival and answers this ask."""
        entry = [time.time(), None]
        with self._lock:
            self.asks.append(entry)

        def on_reply(reply) -> None:
            if reply.ok is None:  # refused (the learner's per-querier rate) or failed: unanswered
                return
            t = time.time()
            version = self.shared.version(reply.ok.payload.to_bytes())
            if version is not None:
                with self._lock:
                    entry[1] = t
                    self.arrivals.append((version, t))

        # on Zenoh's thread (indirect=False): an indirect callback starts a Python thread for every query, which
        # at hundreds of pulling actors a process made the scheduling loop, not the services, the limit
        self._querier.get(zenoh.handlers.Callback(on_reply, indirect=False))

    def take_asks(self) -> list[list]:
        with self._lock:
            out, self.asks = self.asks, []
        return out

    def _on_flow(self, sample) -> None:
        flow = self.shared.flow(sample.payload.to_bytes())
        if flow is None:
            return
        self.insert_ok = flow.insert_ok
        if flow.pages > 1 and protocol.flow_page(self.id, flow.pages) != flow.page:
            return
        mark = flow.actors.get(self.id)
        if mark is not None and mark.incarnation == self.incarnation:
            self.received = mark.received
            with self._lock:  # forget what the replay holds durably
                while self.backlog and self.backlog[0][0] + self.backlog[0][1] <= mark.durable:
                    self.backlog_rows -= self.backlog.popleft()[1]

    def publish(self, rows: TransitionBatch) -> float:
        """Put one numbered message; returns the put's duration in seconds."""
        with self._lock:
            base = self.backlog[0][0] if self.backlog else self.seq
            first = self.seq
            self.seq += len(rows)
        payload = protocol.encode_transitions(self.id, rows, protocol.Stream(self.incarnation, first, base))
        with self._lock:
            self.backlog.append((first, len(rows), payload, time.monotonic()))
            self.backlog_rows += len(rows)
        t0 = time.perf_counter()
        self.pub.put(payload)
        return time.perf_counter() - t0

    def maybe_resend(self) -> int:
        """Put again every kept message past the replay's received mark, once the oldest of them has waited
        RESEND_AFTER_S (and no resend went out in that long); returns the rows resent."""
        now = time.monotonic()
        if self.received >= self.seq or now - self._last_resend < RESEND_AFTER_S:
            return 0
        with self._lock:
            late = [(i, m) for i, m in enumerate(self.backlog) if m[0] + m[1] > self.received]
        if not late or now - late[0][1][3] < RESEND_AFTER_S:
            return 0
        rows = 0
        for i, (first, n, payload, _t) in late:
            self.pub.put(payload)
            with self._lock:
                if i < len(self.backlog) and self.backlog[i][0] == first:
                    self.backlog[i] = (first, n, payload, now)
            rows += n
        self._last_resend = now
        self.resent += rows
        return rows

    def held_back(self) -> str:
        """Why this actor may not publish now ("" when it may): "backlog" or "flow"."""
        if self.backlog_rows >= self.resend_rows:
            return "backlog"
        return "" if self.insert_ok else "flow"

    def take_arrivals(self) -> list[tuple[int, float]]:
        with self._lock:
            out, self.arrivals = self.arrivals, []
        return out

    def close(self) -> bool:
        """Close the session; False when Zenoh's close timed out (the router swamped, as by a ladder's step of
        1 024 sessions): the session is dropped with this object, and the other actors still close."""
        try:
            self.session.close()
        except zenoh.ZError as exc:
            log.debug("synthetic actor %s: close failed: %s", self.id, exc)
            return False
        return True


def drive(actors: list[SyntheticActor], rows: TransitionBatch, seconds: float, steps_per_s: float,
          honour_flow: bool, pull_s: float = 0.0) -> dict:
    """Publish for every actor with a publisher, `steps_per_s` rows a second each (one message of len(rows)
    every len(rows) / steps_per_s seconds, phases staggered), for `seconds`. Held back by flow (when
    `honour_flow`) or by a full backlog, an actor waits RETRY_S and looks again; it never catches up later
    than one period (an actor that paused stepped no env meanwhile). `pull_s` > 0: every actor also asks for
    the learner's weights every `pull_s` seconds (phases staggered). Each put is recorded with the wall time its
    slot was due, and every slot of the schedule that was never put (skipped by a late loop, or still due at the
    end) by its due wall time in `skipped`, so that a window's share of puts can be told from the whole drive's."""
    pubs = [a for a in actors if a.pub is not None]
    period = len(rows) / steps_per_s
    t0 = time.monotonic()
    wall = time.time() - t0  # monotonic -> wall time
    end = t0 + seconds
    firsts = [t0 + period * i / max(1, len(pubs)) for i in range(len(pubs))]
    # what actors stepping at steps_per_s without a pause would have published before `end`
    offered = sum(int((end - f) // period) + 1 for f in firsts if f < end)
    heap = [(f, 0, i) for i, f in enumerate(firsts)]  # (due, 0 publish / 1 pull, index)
    if pull_s > 0:
        heap += [(t0 + pull_s * (i + 0.5) / max(1, len(actors)), 1, i) for i in range(len(actors))]
    heapq.heapify(heap)
    puts: list[tuple[float, float, int, float, float]] = []  # (wall time, put s, rows, lateness s, due wall time)
    skipped: list[float] = []  # due wall times of the slots never put
    deferred = {"flow": 0, "backlog": 0}
    resent = 0
    cpu0 = os.times()
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if not heap:
            time.sleep(min(0.05, end - now))
            continue
        due, kind, i = heap[0]
        if due > now:
            time.sleep(min(due, end) - now)
            continue
        heapq.heappop(heap)
        if kind == 1:
            actors[i].ask()
            heapq.heappush(heap, (max(due + pull_s, now), 1, i))
            continue
        a = pubs[i]
        resent += a.maybe_resend()
        why = a.held_back()
        if why == "backlog" or (why == "flow" and honour_flow):
            deferred[why] += 1
            heapq.heappush(heap, (now + RETRY_S, 0, i))
            continue
        dur = a.publish(rows)
        puts.append((time.time(), dur, len(rows), now - due, due + wall))
        nxt = due + period
        while nxt <= now - period:  # more than one period late: the slots in between are not caught up
            skipped.append(nxt + wall)
            nxt += period
        heapq.heappush(heap, (nxt if nxt > now - period else now, 0, i))
    for due, kind, _ in heap:  # slots due before the end that the loop did not reach
        while kind == 0 and due < end:
            skipped.append(due + wall)
            due += period
    cpu1 = os.times()
    return {"puts": puts, "skipped": skipped, "offered_messages": offered, "deferred_flow": deferred["flow"],
            "deferred_backlog": deferred["backlog"], "resent_rows": resent,
            "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system), "wall_s": time.monotonic() - t0}


def _worker(conn, endpoint: str, run: str, obs_dim: int, state_dim: int, publish_batch: int, resend_rows: int,
            seed: int, pull_s: float = 0.0) -> None:
    """One process of synthetic actors, driven over `conn` ((command, args) in, a dict out)."""
    logging.basicConfig(level=logging.WARNING)
    shared = _Shared()
    rows = synthetic_rows(publish_batch, obs_dim, state_dim, seed)
    actors: dict[str, SyntheticActor] = {}
    while True:
        cmd, args = conn.recv()
        try:
            if cmd == "open":
                t0 = time.perf_counter()
                new = []
                for aid in args["ids"]:  # each kept as it opens: a later one failing leaves them to close
                    new.append(SyntheticActor(aid, endpoint, run, shared, args["transitions"], resend_rows,
                                              pull=pull_s > 0))
                    actors[aid] = new[-1]
                t1 = time.perf_counter()
                # Each new publisher's first put here, before any measured window: a first put costs this process
                # 14-19 ms of CPU in Zenoh's threads and blocks meanwhile (steady puts: under 1 ms), so a step that
                # opened 128 actors at once spent its first 3 s late on its schedule. A real actor pays that once,
                # on its own host, not the services measured.
                for a in new:
                    if a.pub is not None:
                        a.publish(rows)
                conn.send({"open_s": t1 - t0, "first_puts_s": time.perf_counter() - t1})
            elif cmd == "drive":
                for a in actors.values():
                    a.take_arrivals()  # arrivals (and asks) before the window are not its own
                    a.take_asks()
                out = drive(list(actors.values()), rows, args["seconds"], args["steps_per_s"], args["honour_flow"],
                            pull_s)
                out["arrivals"] = {aid: a.take_arrivals() for aid, a in actors.items()}
                out["asks"] = {aid: a.take_asks() for aid, a in actors.items()}
                out["weights_bytes"] = shared.weights_bytes
                out["message_bytes"] = len(protocol.encode_transitions("x" * 8, rows, protocol.Stream(1, 0, 0)))
                conn.send(out)
            elif cmd == "close":
                closed = [actors.pop(aid).close() for aid in args["ids"] if aid in actors]
                conn.send({"close_failed": closed.count(False)})
            elif cmd == "stop":
                closed = [a.close() for a in actors.values()]
                conn.send({"close_failed": closed.count(False)})
                return
            else:
                conn.send({"error": f"unknown command {cmd!r}"})
        except Exception as exc:  # reported to the bench, which raises it there
            log.exception("synthetic actors: %s failed", cmd)
            conn.send({"error": f"{cmd}: {type(exc).__name__}: {exc}"})


class ActorPool:
    """`processes` worker processes (spawned: each opens its own sessions) holding synthetic actors."""

    def __init__(self, endpoint: str, run: str, obs_dim: int, state_dim: int, publish_batch: int,
                 resend_rows: int, processes: int = 2, pull_s: float = 0.0):
        ctx = mp.get_context("spawn")
        self.conns = []
        self.procs = []
        self.where: dict[str, int] = {}
        self._next = 0
        for k in range(processes):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, endpoint, run, obs_dim, state_dim, publish_batch,
                                                   resend_rows, k, pull_s), daemon=True,
                           name=f"synthetic-actors-{k}")
            p.start()
            self.conns.append(parent)
            self.procs.append(p)

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def _all(self, cmd: str, args_for) -> list[dict]:
        for k, c in enumerate(self.conns):
            c.send((cmd, args_for(k)))
        out, errors = [], []
        for k, c in enumerate(self.conns):  # every answer read, so that the next command reads its own
            if not c.poll(600):
                raise RuntimeError(f"synthetic actor process {k} did not answer {cmd!r} in 600 s")
            r = c.recv()
            if "error" in r:
                errors.append(f"synthetic actor process {k}: {r['error']}")
            out.append(r)
        if errors:
            raise RuntimeError("; ".join(errors))
        return out

    def open(self, ids: list[str], transitions: bool) -> float:
        """Open actors round robin over the processes; returns the seconds the slowest process took."""
        for aid in ids:
            if aid not in self.where:
                self.where[aid] = self._next % len(self.conns)
                self._next += 1
        per = [[a for a in ids if self.where[a] == k] for k in range(len(self.conns))]
        return max(r["open_s"] for r in self._all("open", lambda k: {"ids": per[k], "transitions": transitions}))

    def drive(self, seconds: float, steps_per_s: float, honour_flow: bool) -> list[dict]:
        args = {"seconds": seconds, "steps_per_s": steps_per_s, "honour_flow": honour_flow}
        return self._all("drive", lambda k: args)

    def close(self, ids: list[str]) -> None:
        per = [[a for a in ids if self.where.get(a) == k] for k in range(len(self.conns))]
        failed = sum(r["close_failed"] for r in self._all("close", lambda k: {"ids": per[k]}))
        for a in ids:
            self.where.pop(a, None)
        if failed:
            log.warning("synthetic actors: %d of %d sessions timed out closing (dropped instead)", failed, len(ids))

    def stop(self) -> None:
        for k, c in enumerate(self.conns):
            try:
                c.send(("stop", {}))
                if c.poll(30):
                    c.recv()
            except (OSError, EOFError):
                log.warning("synthetic actor process %d was gone at stop", k)
        for p in self.procs:
            p.join(10)
            if p.is_alive():
                p.kill()
                p.join()
