"""Replay service: the ring buffer and rate limiter behind Zenoh, with atomic snapshots.

Ingest: a subscriber on `transitions/*` decodes and validates every batch; a bad one is counted
(`rejected`) and dropped, a good one is stored. Inserts are never refused (that would lose data):
when the limiter says inserts are running ahead of sampling, the service raises back-pressure on
`replay/flow` and actors pause before their next env step. Sampling: a queryable on
`replay/sample` answers each request with n uniformly drawn transitions, or "not ready" while the
limiter holds the learner back.

Admission (a hostile or runaway actor must not hurt the others; each refusal is counted, none raised):
- ``rejected_bounds``: a batch with |reward| beyond ``protocol.reward_bound(env, n_step)`` (the env's reward
  weights times n_step), |obs| beyond ``protocol.obs_bound(env)`` (state mode: the env's clip) or n_steps
  beyond ``[agent] n_step``: in the protocol's range, impossible from the env (``replay.check_reward_bound``).
- ``rejected_rate``: an actor id over ``replay.max_rows_per_s_per_actor`` (token bucket, burst 2 s).
- ``rejected_quota``: an actor holding more than ``max(replay.max_share_per_actor, 1 / active actors)`` of a
  full buffer (its rows would evict others'), or a new actor id beyond ``replay.max_actors``.
  A refused numbered message is not lost: the actor still holds it and resends it (the replay's received mark
  did not move), so quotas and rates slow an actor down and never drop honest rows.
- An actor id not heard from for ``replay.actor_expiry_s`` leaves the stream marks once its rows are durable
  (``actors_expired``): it no longer goes out in flow messages nor into snapshots. Flow marks of more actors
  than one message holds go out in pages (``protocol.paginate_marks``, ``flow_pages``).
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common.agent.buffer import ReplayBuffer
from common.agent.rate_limiter import RateLimiter
from common.agent.spec import OBS_DIM
from common.agent.types import ACT_DIM
from common.config import RunConfig
from common.persist import (
    EXIT_CONFIG,
    PREV_SUFFIX,
    ConfigMismatchError,
    Persister,
    atomic_write,
    clean_temp,
    load_generations,
    previous,
)
from common.service import RateMeter, ServiceShell, TokenBuckets
from common.wire import protocol
from services.replay.log import ReplayLog, read_segments
from services.replay.streams import StreamTracker

log = logging.getLogger(__name__)

def snapshot_state(buffer: ReplayBuffer, limiter: RateLimiter, extra: dict) -> tuple[dict, dict]:
    """A consistent copy of buffer rows and counters plus limiter counters (take it under the lock)."""
    state = buffer.state()
    arrays = {k: v.copy() for k, v in state.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
    meta.update({f"limiter_{k}": v for k, v in limiter.state().items()})
    meta.update(extra)
    return arrays, meta


def write_snapshot(tmp: Path, arrays: dict, meta: dict) -> None:
    """Write a `snapshot_state` copy as one .npz file (atomic replacement is the caller's)."""
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays, **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})


def save_snapshot(path: Path, arrays: dict, meta: dict) -> None:
    atomic_write(path, lambda tmp: write_snapshot(tmp, arrays, meta))


def load_snapshot(path: Path, limiter_settings: dict,
                  expect: dict | None = None) -> tuple[ReplayBuffer, RateLimiter, dict]:
    """``expect`` ({"capacity": ..., "obs_dim": ...}): the run's config; a snapshot written under other values
    raises ConfigMismatchError (it is whole: it is kept, not set aside, and the replay refuses to start)."""
    with np.load(path, allow_pickle=False) as z:
        state = {k: z[k] for k in z.files if not k.startswith("meta_")}
        meta = {k[5:]: z[k].item() for k in z.files if k.startswith("meta_")}
    meta.setdefault("state_dim", 0)  # written before the privileged state
    wrong = {k: (meta.get(k), v) for k, v in (expect or {}).items() if meta.get(k) != v}
    if wrong:
        told = ", ".join(f"{k} {got} (config: {want})" for k, (got, want) in wrong.items())
        raise ConfigMismatchError(
            f"the replay snapshot {path} was written with {told}; refusing to start. Restore the run's config, or "
            f"move {path.name} (and {path.name}{PREV_SUFFIX}) away / start without --resume to begin afresh")
    state.update({k: meta[k] for k in ("capacity", "obs_dim", "act_dim", "state_dim", "pos", "size", "total_inserted")})
    buffer = ReplayBuffer.from_state(state)
    lim_state = {k[8:]: v for k, v in meta.items() if k.startswith("limiter_")}
    limiter = RateLimiter.from_state(lim_state, **limiter_settings)
    return buffer, limiter, meta


class ReplayServer:
    """Wires ReplayBuffer + RateLimiter + the log to the bus. Zenoh callbacks run on its threads.

    Durability: every stored message is appended to the log (queued in memory, written in groups by the
    log's writer thread); about once a second the log is written out and fsync'ed (group commit) and the
    per-actor durable watermarks advance to what it holds and go out on `replay/flow`.
    Actors keep what is not durable yet and resend it to a restarted replay. Snapshots (in a thread
    of their own) rotate the log, so recovery is: the newest loadable snapshot, then the log after it.
    """

    def __init__(self, shell: ServiceShell, capacity: int, samples_per_insert: float, min_size_to_sample: int,
                 error_buffer: float, max_sample_batch: int, snapshot_file: Path, snapshot_interval_s: float,
                 seed: int, resume: bool, log_enabled: bool = True, commit_interval_s: float = 1.0,
                 log_direct: bool = True, obs_dim: int = OBS_DIM, actor_expiry_s: float = 3600.0,
                 max_actors: int = 1024, max_rows_per_s_per_actor: float = 0.0, max_share_per_actor: float = 1.0,
                 reward_bound: float | None = None, max_n_step: int | None = None, obs_bound: float | None = None,
                 state_dim: int = 0, state_bound: float | None = None):
        self.shell = shell
        self.actor_expiry_s = actor_expiry_s
        self.max_actors = max_actors
        self.max_rows_per_s = max_rows_per_s_per_actor
        self.max_share = max_share_per_actor
        self.reward_bound = reward_bound
        self.max_n_step = max_n_step
        self.obs_bound = obs_bound
        self.state_bound = state_bound  # the env clips its privileged state to this (STATE_BOUND)
        self.rejected_bounds = self.rejected_rate = self.rejected_quota = 0
        self.actors_expired = 0
        self.flow_pages = 1
        self._heard: dict[str, float] = {}  # actor id -> when its last message was admitted (monotonic)
        self._tokens = TokenBuckets(max_rows_per_s_per_actor, 2.0 * max_rows_per_s_per_actor, max_keys=1 << 62)
        self._owner_idx: dict[str, int] = {}  # actor id -> the index its buffer slots are marked with
        self._held: dict[int, int] = {}  # index -> rows of that actor in the buffer
        self._next_idx = 0
        self._n_active = 1
        self._n_active_at = -1e9
        self.obs_dim = obs_dim
        self.state_dim = state_dim  # > 0: rows carry the privileged state (asymmetric actor-critic)
        self.max_sample_batch = max_sample_batch
        self.snapshot_file = snapshot_file
        self.snapshot_interval_s = snapshot_interval_s
        self.commit_interval_s = commit_interval_s
        self.persist = Persister()
        self.epoch = secrets.randbits(62) + 1
        self.lock = threading.Lock()
        self.tracker = StreamTracker()
        settings = dict(samples_per_insert=samples_per_insert, min_size_to_sample=min_size_to_sample,
                        error_buffer=error_buffer)
        self.buffer = ReplayBuffer(capacity, obs_dim, ACT_DIM, state_dim)
        self.limiter = RateLimiter(**settings)
        self.recovered_from_log = 0
        self.bad_log_frames = 0
        self.log_broken = False  # a log write failed: rows in memory are not in the log; appends pause
        self._healing = False  # a snapshot that holds those rows is being written
        log_folder = snapshot_file.parent / "log"
        log_from = 0
        if resume:
            t0 = time.perf_counter()
            expect = {"capacity": capacity, "obs_dim": obs_dim, "state_dim": state_dim}
            loaded = load_generations(snapshot_file, lambda p: load_snapshot(p, settings, expect), "replay snapshot")
            if loaded is not None:
                (self.buffer, self.limiter, meta), used = loaded
                self.tracker = StreamTracker.from_state(json.loads(meta.get("streams", "{}")))
                log_from = int(meta.get("log_from", 0))
                log.info("replay restored %d transitions (%d inserted in all) from %s", self.buffer.size,
                         self.buffer.total_inserted, used)
            if log_enabled:
                self._recover_log(log_folder, log_from)
            if self.recovered_from_log:  # samples since the snapshot were not logged: assume all were drawn
                self.limiter.assume_allowance_used()
            self.tracker.all_durable()
            log.info("replay recovery: %d transitions from the log, %.2f s", self.recovered_from_log,
                     time.perf_counter() - t0)
        else:  # a new run: files an older run left here must not come back at the first restart
            for old in (snapshot_file, previous(snapshot_file)):
                old.unlink(missing_ok=True)
            clean_temp(snapshot_file)  # (load_generations does it on resume)
        self._owner = np.full(self.buffer.capacity, -1, np.int32)  # which actor wrote each slot (-1: unknown)
        now = time.monotonic()
        self._heard = {a: now for a in self.tracker.actors}  # restored actors get a full expiry window
        self.log = ReplayLog(log_folder, fresh=not resume, direct=log_direct) if log_enabled else None
        self._prev_log_from = log_from
        self.rng = np.random.default_rng(seed)
        self.inserts = RateMeter()
        self.samples = RateMeter()
        self.batches = RateMeter()
        self.not_ready = 0
        self.encode_errors = 0  # stats or flow messages that failed to encode (counted, logged, never fatal)
        self.per_actor: dict[str, int] = {}
        self._insert_ok = True
        self._snapshot_thread: threading.Thread | None = None
        keys = shell.keys
        s = shell.session
        self._flow = s.declare_publisher(keys.flow)
        # indirect=False: the handlers run on Zenoh's own threads (they only decode, copy and reply;
        # nothing in them blocks), saving a hop to a Python thread per message.
        self._sub = s.declare_subscriber(keys.transitions_all, zenoh.handlers.Callback(
            self._on_transitions, indirect=False))
        self._queryable = s.declare_queryable(keys.replay_sample, zenoh.handlers.Callback(
            self._on_sample, indirect=False))
        self.publish_flow()

    def _recover_log(self, folder: Path, first: int) -> None:
        for payload in read_segments(folder, first):
            try:
                m = protocol.decode_transition_message(payload, self.obs_dim, ACT_DIM, copy=False,
                                                     state_dim=self.state_dim)
            except protocol.ProtocolError as exc:
                self.bad_log_frames += 1
                log.warning("replay log: a frame does not decode (%s); skipped", exc)
                continue
            self.recovered_from_log += self._store(m, None)

    def _store(self, m: protocol.TransitionsMessage, payload: bytes | None) -> int:
        """Admit and store one decoded message (call under the lock); log it when `payload` is given.
        Returns the rows stored (0: a duplicate or a message waiting for the resend)."""
        rows = self.tracker.admit(m.actor, m.stream, len(m.batch))
        if rows is None:
            return 0
        batch = m.batch if rows == slice(0, len(m.batch)) else m.batch.select(rows)
        n = len(batch)
        if n == 0:
            return 0
        self.buffer.add(batch)
        self.limiter.on_insert(n)
        if payload is not None and self.log is not None and not self.log_broken:
            try:
                self.log.append(payload)
            except OSError as exc:  # a full or failing disk: stored in memory, not durable
                self._log_failed(exc)
            else:
                if m.stream is not None:  # only now may a group commit call these rows durable
                    self.tracker.mark_logged(m.actor)
        return n

    def _log_failed(self, exc: OSError) -> None:
        """From here on nothing becomes durable until a snapshot (which holds every row) is written."""
        self.persist.errors += 1
        self.persist.last_error = f"{type(exc).__name__}: {exc}"
        if not self.log_broken:
            log.error("replay log write failed (%s): durable marks hold still until a snapshot succeeds; "
                      "actors keep their rows meanwhile", exc)
        self.log_broken = True

    # Zenoh threads ---------------------------------------------------------------------------
    def _on_transitions(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            actor = self.shell.keys.actor_of(str(sample.key_expr))
            m = protocol.decode_transition_message(payload, self.obs_dim, ACT_DIM, copy=False,
                                                     state_dim=self.state_dim)
            if m.actor != actor:
                raise protocol.ProtocolError(f"actor id in message {m.actor!r} differs from key's {actor!r}")
        except protocol.ProtocolError as exc:
            self.shell.reject("transitions", exc)
            return
        with self.lock:
            if self._admit(actor, m):
                pos = self.buffer._pos
                n = self._store(m, payload)
                if n:
                    self._account(actor, pos, n)
                    if self.max_rows_per_s > 0:  # only stored rows spend tokens (not duplicates, not a gap's wait)
                        self._tokens.spend(actor, n)
                    self.inserts.add(n)
                    self.per_actor[actor] = self.per_actor.get(actor, 0) + n
            ok = self.limiter.can_insert(1)
        self._set_insert_ok(ok)

    def _admit(self, actor: str, m: protocol.TransitionsMessage) -> bool:
        """Bounds, actor count, rate and share of the buffer (under the lock); False: refused and counted."""
        batch, n = m.batch, len(m.batch)
        if self.reward_bound is not None and float(np.abs(batch.reward).max()) > self.reward_bound:
            return self._refuse("bounds", actor, f"|reward| {float(np.abs(batch.reward).max()):.3g} beyond the "
                                f"env's bound {self.reward_bound:g}")
        if self.max_n_step is not None and int(batch.n_steps.max()) > self.max_n_step:
            return self._refuse("bounds", actor, f"n_steps {int(batch.n_steps.max())} beyond n_step {self.max_n_step}")
        if self.obs_bound is not None:
            big = max(float(np.abs(batch.obs).max()), float(np.abs(batch.next_obs).max()))
            if big > self.obs_bound:
                return self._refuse("bounds", actor, f"|obs| {big:.3g} beyond the env's bound {self.obs_bound:g}")
        if self.state_bound is not None and batch.state.size:
            big = max(float(np.abs(batch.state).max()), float(np.abs(batch.next_state).max()))
            if big > self.state_bound:
                return self._refuse("bounds", actor, f"|state| {big:.3g} beyond the env's bound {self.state_bound:g}")
        now = time.monotonic()
        if actor not in self._heard and len(self._heard) >= self.max_actors:
            return self._refuse("quota", actor, f"{len(self._heard)} actor ids tracked already (max_actors)")
        if self.max_rows_per_s > 0:
            if n > self._tokens.level(actor, now):
                return self._refuse("rate", actor, f"over {self.max_rows_per_s:g} rows/s")
        cap = self.buffer.capacity
        if self.max_share < 1.0 and self.buffer.size + n > cap:  # its rows would evict someone's
            if now - self._n_active_at > 0.25:  # actors heard from in the last 30 s
                self._n_active = sum(1 for t in self._heard.values() if now - t < 30.0) + (actor not in self._heard)
                self._n_active_at = now
            quota = cap * max(self.max_share, 1.0 / max(1, self._n_active))
            held = self._held.get(self._owner_idx.get(actor, -1), 0)
            if held + n > quota:
                return self._refuse("quota", actor, f"holds {held} of {cap} rows (quota {quota:.0f})")
        self._heard[actor] = now
        return True

    def _refuse(self, why: str, actor: str, detail: str) -> bool:
        name = f"rejected_{why}"
        k = getattr(self, name) + 1
        setattr(self, name, k)
        if k <= 5 or k % 1000 == 0:
            log.warning("replay refused a batch of actor %s (%s #%d): %s", actor, name, k, detail)
        return False

    def _account(self, actor: str, pos: int, n: int) -> None:
        """The n rows just written from slot `pos` belong to `actor` (for the share of the buffer it holds)."""
        if self.max_share >= 1.0:
            return
        idx = self._owner_idx.get(actor)
        if idx is None:
            idx = self._owner_idx[actor] = self._next_idx
            self._next_idx += 1
        cap = self.buffer.capacity
        m = min(n, cap)
        slots = (pos + (n - m) + np.arange(m)) % cap
        old = self._owner[slots]
        vals, counts = np.unique(old[old >= 0], return_counts=True)
        for v, c in zip(vals.tolist(), counts.tolist(), strict=True):
            left = self._held.get(v, 0) - c
            if left > 0:
                self._held[v] = left
            else:
                self._held.pop(v, None)
        self._owner[slots] = idx
        self._held[idx] = self._held.get(idx, 0) + m

    def expire_actors(self, now: float | None = None) -> int:
        """Forget actor ids not heard from for actor_expiry_s whose rows are durable; refresh the active count."""
        now = time.monotonic() if now is None else now
        gone = 0
        with self.lock:
            for actor, t in list(self._heard.items()):
                if now - t > self.actor_expiry_s and self.tracker.expire(actor):
                    del self._heard[actor]
                    self._tokens.forget(actor)
                    self.per_actor.pop(actor, None)
                    idx = self._owner_idx.pop(actor, None)
                    if idx is not None:  # its rows stay in the buffer, counted for nobody
                        self._held.pop(idx, None)
                    gone += 1
            self.actors_expired += gone
        if gone:
            log.info("replay: %d actor id(s) not heard from for %.0f s expired", gone, self.actor_expiry_s)
        return gone

    def _on_sample(self, query) -> None:
        with query:
            try:
                payload = query.payload
                if payload is None:
                    raise protocol.ProtocolError("sample query without a payload")
                req = protocol.decode_sample_request(payload.to_bytes(), max_n=self.max_sample_batch)
            except protocol.ProtocolError as exc:
                self.shell.reject("sample request", exc)
                query.reply_err(str(exc).encode())
                return
            with self.lock:
                if self.buffer.size == 0 or not self.limiter.can_sample(req.n):
                    reason = (f"replay has {self.buffer.size} of {self.limiter.min_size_to_sample} transitions"
                              if self.limiter.inserts < self.limiter.min_size_to_sample
                              else "rate limited: waiting for inserts")
                    self.not_ready += 1
                    batch = None
                else:
                    batch = self.buffer.sample(req.n, self.rng)
                    self.limiter.on_sample(req.n)
                    self.samples.add(req.n)
                    self.batches.add(1)
                    reason = ""
                ok = self.limiter.can_insert(1)
            query.reply(query.key_expr, protocol.encode_sample_reply(req.request_id, batch, reason))
        self._set_insert_ok(ok)

    def _set_insert_ok(self, ok: bool) -> None:
        """Tell the actors at once when the limiter's verdict on inserts changes."""
        if ok != self._insert_ok:
            self._insert_ok = ok
            self.publish_flow()

    # main thread -----------------------------------------------------------------------------
    def publish_flow(self) -> None:
        try:
            with self.lock:
                pages = protocol.paginate_marks(self.tracker.marks())
                payloads = [protocol.encode_flow(self._insert_ok, self.buffer.size, self.epoch, marks, i, len(pages),
                                                self.buffer.total_inserted)
                            for i, marks in enumerate(pages)]
                self.flow_pages = len(pages)
        except (ValueError, TypeError, OverflowError) as exc:
            self._encode_failed("flow", exc)
            return
        for payload in payloads:
            self._flow.put(payload)

    def _encode_failed(self, what: str, exc: Exception) -> None:
        """A message of ours that does not encode is a bug or a poisoned state: count it, log it, go on."""
        self.encode_errors += 1
        if self.encode_errors <= 5 or self.encode_errors % 1000 == 0:
            log.error("replay: the %s message does not encode (%s); encode_errors=%d", what, exc, self.encode_errors)

    def _publish_stats(self, force: bool = False) -> None:
        try:
            self.shell.maybe_publish_stats(self.stats, force=force)
        except (ValueError, TypeError, OverflowError) as exc:
            self._encode_failed("stats", exc)

    def commit(self) -> None:
        """Group commit: fsync the log, then advance the durable watermarks to what it holds."""
        if self.log is None:
            with self.lock:
                self.tracker.all_durable()
            return
        try:
            with self.lock:  # looked at under the lock: an append failing meanwhile cannot slip past
                if self.log_broken or self._healing:  # only the pending snapshot can make rows durable now
                    return
                token = self.log.flush()
                # rows whose append succeeded (not merely received: a failed append leaves them out)
                marks = self.tracker.logged_marks()
            self.log.sync(token)  # returns once every frame appended before the flush is written and fsync'ed
        except OSError as exc:
            with self.lock:
                self._log_failed(exc)
            return
        with self.lock:
            self.tracker.make_durable(marks)

    def stats(self) -> dict:
        with self.lock:
            t = self.tracker
            return {
                "size": self.buffer.size,
                "capacity": self.buffer.capacity,
                "total_inserted": self.buffer.total_inserted,
                "total_sampled": self.limiter.samples,
                "inserts_per_s": self.inserts.tick(),
                "samples_per_s": self.samples.tick(),
                "batches_per_s": self.batches.tick(),
                "not_ready": self.not_ready,
                "insert_ok": self._insert_ok,
                "actors": len(self.per_actor),
                "lost": t.lost,
                "duplicates": t.duplicates,
                "out_of_order": t.out_of_order,
                "missing": t.missing,
                "not_durable": sum(s.received - s.durable for s in t.actors.values()),
                "recovered_from_log": self.recovered_from_log,
                "bad_log_frames": self.bad_log_frames,
                "persist_errors": self.persist.errors,
                "log": self.log is not None,
                "log_bytes": self.log.bytes_written if self.log else 0,
                "log_writes": self.log.writes if self.log else 0,
                "log_direct": bool(self.log is not None and self.log.direct),
                "log_wait_s": self.log.wait_s if self.log else 0.0,  # ingest held back by the disk
                "epoch": self.epoch,
                "encode_errors": self.encode_errors,
                "rejected_bounds": self.rejected_bounds,
                "rejected_rate": self.rejected_rate,
                "rejected_quota": self.rejected_quota,
                "actors_expired": self.actors_expired,
                "actors_tracked": len(self._heard),
                "flow_pages": self.flow_pages,
            }

    def _snapshot_copy(self) -> tuple[dict, dict, dict]:
        with self.lock:  # copy and rotate under the lock (fast); write outside it
            log_from = 0
            if self.log is not None:
                try:
                    log_from = self.log.rotate()
                    if self.log_broken:  # rows from here on go to the new segment; older ones need this snapshot
                        self.log_broken, self._healing = False, True
                except OSError as exc:
                    self._log_failed(exc)
                    log_from = self.log.segment
            extra = {"rejected": self.shell.rejected, "log_from": log_from,
                     "streams": json.dumps(self.tracker.state())}
            arrays, meta = snapshot_state(self.buffer, self.limiter, extra)
            return arrays, meta, self.tracker.received_marks()

    def _write_snapshot(self, arrays: dict, meta: dict, marks: dict) -> None:
        t0 = time.perf_counter()
        if not self.persist.write(self.snapshot_file, lambda tmp: write_snapshot(tmp, arrays, meta), "replay snapshot"):
            with self.lock:
                if self._healing:  # the rows only this snapshot held are still in memory only
                    self._healing, self.log_broken = False, True
            return
        with self.lock:  # every row in the snapshot is durable now, whatever happened to the log
            self.tracker.make_durable(marks)
            if self._healing:
                self._healing = False
                log.info("replay snapshot written: rows are durable again and the log is back on")
        if self.log is not None:  # keep the segments the previous generation needs, drop older ones
            self.log.drop_before(self._prev_log_from)
            self._prev_log_from = meta["log_from"]
        log.info("replay snapshot: %d transitions to %s in %.2f s", meta["size"], self.snapshot_file,
                 time.perf_counter() - t0)

    def snapshot(self, background: bool = False) -> None:
        if self._snapshot_thread is not None and self._snapshot_thread.is_alive():
            if background:
                return  # one at a time
            self._snapshot_thread.join()
        arrays, meta, marks = self._snapshot_copy()
        if background:
            self._snapshot_thread = threading.Thread(target=self._write_snapshot, args=(arrays, meta, marks),
                                                     name="replay-snapshot", daemon=True)
            self._snapshot_thread.start()
        else:
            self._write_snapshot(arrays, meta, marks)

    def serve(self) -> None:
        last_snapshot = last_commit = last_expiry = time.monotonic()
        last_flow = 0.0
        while not self.shell.stop.wait(0.05):
            self._publish_stats()
            now = time.monotonic()
            if now - last_expiry >= 1.0:
                self.expire_actors(now)
                last_expiry = now
            if now - last_commit >= self.commit_interval_s:
                self.commit()
                last_commit = now
                last_flow = 0.0  # tell the actors the new durable marks at once
            if now - last_flow > 0.25:  # repeat the flow state for late joiners and lost samples
                self.publish_flow()
                last_flow = now
            due = self.snapshot_interval_s > 0 and now - last_snapshot > self.snapshot_interval_s
            if due or (self.log_broken and now - last_snapshot > self.persist.retry_s):
                self.snapshot(background=True)
                last_snapshot = now
        self._sub.undeclare()
        self._queryable.undeclare()
        self.commit()
        self.snapshot()
        if self.log is not None:
            try:
                self.log.close()
            except OSError as exc:
                self._log_failed(exc)
        self.publish_flow()
        self._publish_stats(force=True)


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run the replay service until stopped (SIGTERM/SIGINT or a shutdown on the bus). A snapshot written under
    another capacity or obs_dim ends it at once with EXIT_CONFIG (78) and one clear error line."""
    with ServiceShell("replay", service_id, config, connect) as shell:
        try:
            server = _make_server(shell, config, resume)
        except ConfigMismatchError as exc:
            log.error("%s", exc)
            raise SystemExit(EXIT_CONFIG) from exc
        server.serve()


def _make_server(shell: ServiceShell, config: RunConfig, resume: bool) -> ReplayServer:
    rc, ag = config.replay, config.agent
    return ReplayServer(
        shell, capacity=ag.capacity, samples_per_insert=ag.samples_per_insert,
        min_size_to_sample=ag.min_size_to_sample, error_buffer=ag.error_buffer,
        max_sample_batch=rc.max_sample_batch, snapshot_file=config.paths.snapshot,
        snapshot_interval_s=rc.snapshot_interval_s, seed=config.seed, resume=resume,
        log_enabled=rc.log, commit_interval_s=rc.commit_interval_s, log_direct=rc.log_direct, obs_dim=config.obs_dim,
        actor_expiry_s=rc.actor_expiry_s, max_actors=rc.max_actors,
        max_rows_per_s_per_actor=rc.max_rows_per_s_per_actor, max_share_per_actor=rc.max_share_per_actor,
        reward_bound=protocol.reward_bound(config.env, ag.n_step) if rc.check_reward_bound else None,
        max_n_step=ag.n_step, obs_bound=_tighter_obs_bound(config) if rc.check_reward_bound else None,
        state_dim=config.state_dim, state_bound=protocol.state_bound() if rc.check_reward_bound else None,
    )


def _tighter_obs_bound(config: RunConfig) -> float | None:
    """The env's observation bound where it is tighter than the decoder's MAX_ABS_OBS (state mode); None where it
    is not (depth mode): the decoder already refused beyond it, so ingest need not scan the rows again."""
    bound = protocol.obs_bound(config.env)
    return bound if bound < protocol.MAX_ABS_OBS else None
