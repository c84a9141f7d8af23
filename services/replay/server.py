"""Replay service: the ring buffer and rate limiter behind Zenoh, with atomic snapshots.

Ingest: a subscriber on `transitions/*` decodes and validates every batch; a bad one is counted
(`rejected`) and dropped, a good one is stored. Inserts are never refused (that would lose data):
when the limiter says inserts are running ahead of sampling, the service raises back-pressure on
`replay/flow` and actors pause before their next env step. Sampling: a queryable on
`replay/sample` answers each request with n uniformly drawn transitions, or "not ready" while the
limiter holds the learner back.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common import protocol
from common.buffer import ReplayBuffer
from common.config import RunConfig
from common.protocol import ACT_DIM, OBS_DIM
from common.service import RateMeter, ServiceShell, atomic_write
from services.replay.rate_limiter import RateLimiter

log = logging.getLogger(__name__)

def snapshot_state(buffer: ReplayBuffer, limiter: RateLimiter, extra: dict) -> tuple[dict, dict]:
    """A consistent copy of buffer rows and counters plus limiter counters (take it under the lock)."""
    state = buffer.state()
    arrays = {k: v.copy() for k, v in state.items() if isinstance(v, np.ndarray)}
    meta = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
    meta.update({f"limiter_{k}": v for k, v in limiter.state().items()})
    meta.update(extra)
    return arrays, meta


def save_snapshot(path: Path, arrays: dict, meta: dict) -> None:
    """Write a `snapshot_state` copy as one atomically replaced .npz file."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})

    atomic_write(path, write)


def load_snapshot(path: Path, limiter_settings: dict) -> tuple[ReplayBuffer, RateLimiter, dict]:
    with np.load(path, allow_pickle=False) as z:
        state = {k: z[k] for k in z.files if not k.startswith("meta_")}
        meta = {k[5:]: z[k].item() for k in z.files if k.startswith("meta_")}
    state.update({k: meta[k] for k in ("capacity", "obs_dim", "act_dim", "pos", "size", "total_inserted")})
    buffer = ReplayBuffer.from_state(state)
    lim_state = {k[8:]: v for k, v in meta.items() if k.startswith("limiter_")}
    limiter = RateLimiter.from_state(lim_state, **limiter_settings)
    return buffer, limiter, meta


class ReplayServer:
    """Wires ReplayBuffer + RateLimiter to the bus. Thread-safe: Zenoh callbacks run on its threads."""

    def __init__(self, shell: ServiceShell, capacity: int, samples_per_insert: float, min_size_to_sample: int,
                 error_buffer: float, max_sample_batch: int, snapshot_file: Path, snapshot_interval_s: float,
                 seed: int, resume: bool):
        self.shell = shell
        self.max_sample_batch = max_sample_batch
        self.snapshot_file = snapshot_file
        self.snapshot_interval_s = snapshot_interval_s
        settings = dict(samples_per_insert=samples_per_insert, min_size_to_sample=min_size_to_sample,
                        error_buffer=error_buffer)
        if resume and snapshot_file.exists():
            self.buffer, self.limiter, meta = load_snapshot(snapshot_file, settings)
            log.info("replay restored %d transitions (%d inserted in all) from %s", self.buffer.size,
                     self.buffer.total_inserted, snapshot_file)
        else:
            self.buffer = ReplayBuffer(capacity, OBS_DIM, ACT_DIM)
            self.limiter = RateLimiter(**settings)
        self.rng = np.random.default_rng(seed)
        self.lock = threading.Lock()
        self.inserts = RateMeter()
        self.samples = RateMeter()
        self.batches = RateMeter()
        self.not_ready = 0
        self.per_actor: dict[str, int] = {}
        self._insert_ok = True
        keys = shell.keys
        s = shell.session
        self._flow = s.declare_publisher(keys.flow)
        # indirect=False: the handlers run on Zenoh's own threads (they only decode, copy and reply;
        # nothing in them blocks), saving a hop to a Python thread per message.
        self._sub = s.declare_subscriber(keys.transitions_all, zenoh.handlers.Callback(
            self._on_transitions, indirect=False))
        self._queryable = s.declare_queryable(keys.replay_sample, zenoh.handlers.Callback(
            self._on_sample, indirect=False))

    # Zenoh threads ---------------------------------------------------------------------------
    def _on_transitions(self, sample) -> None:
        try:
            actor = self.shell.keys.actor_of(str(sample.key_expr))
            sender, batch = protocol.decode_transitions(sample.payload.to_bytes(), OBS_DIM, ACT_DIM, copy=False)
            if sender != actor:
                raise protocol.ProtocolError(f"actor id in message {sender!r} differs from key's {actor!r}")
        except protocol.ProtocolError as exc:
            self.shell.reject("transitions", exc)
            return
        n = len(batch)
        with self.lock:
            self.buffer.add(batch)
            self.limiter.on_insert(n)
            self.inserts.add(n)
            self.per_actor[actor] = self.per_actor.get(actor, 0) + n
            ok = self.limiter.can_insert(1)
        self._set_insert_ok(ok)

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
            self._flow.put(protocol.encode_flow(ok, self.buffer.size))

    # main thread -----------------------------------------------------------------------------
    def stats(self) -> dict:
        with self.lock:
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
            }

    def snapshot(self) -> None:
        t0 = time.perf_counter()
        with self.lock:  # copy under the lock (fast); write outside it, so ingest never waits on the disk
            arrays, meta = snapshot_state(self.buffer, self.limiter, {"rejected": self.shell.rejected})
        save_snapshot(self.snapshot_file, arrays, meta)
        size = meta["size"]
        log.info("replay snapshot: %d transitions to %s in %.2f s", size, self.snapshot_file,
                 time.perf_counter() - t0)

    def serve(self) -> None:
        last_snapshot = time.monotonic()
        last_flow = 0.0
        while not self.shell.stop.wait(0.05):
            self.shell.maybe_publish_stats(self.stats)
            now = time.monotonic()
            if now - last_flow > 0.25:  # repeat the flow state for late joiners and lost samples
                self._flow.put(protocol.encode_flow(self._insert_ok, self.buffer.size))
                last_flow = now
            if self.snapshot_interval_s > 0 and now - last_snapshot > self.snapshot_interval_s:
                self.snapshot()
                last_snapshot = now
        self._sub.undeclare()
        self._queryable.undeclare()
        self.snapshot()
        self.shell.maybe_publish_stats(self.stats, force=True)


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run the replay service until stopped (SIGTERM/SIGINT or a shutdown on the bus)."""
    rc = config.replay
    with ServiceShell("replay", service_id, config, connect) as shell:
        server = ReplayServer(
            shell, capacity=rc.capacity, samples_per_insert=rc.samples_per_insert,
            min_size_to_sample=rc.min_size_to_sample, error_buffer=rc.error_buffer,
            max_sample_batch=rc.max_sample_batch, snapshot_file=config.paths.snapshot,
            snapshot_interval_s=rc.snapshot_interval_s, seed=config.seed, resume=resume,
        )
        server.serve()
