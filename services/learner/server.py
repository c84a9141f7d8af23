"""Learner service: DDPG fed by the replay service, weights broadcast to actors, atomic checkpoints.

The sampler keeps `prefetch` sample queries in flight, so the bus round trip overlaps the update.
Weights go out on `weights` every `publish_every` updates with version = number of updates so far
(monotonic, restored on resume); a queryable on the same key answers late-joining actors with the
latest weights. Policy lag = current version - the version that produced each sampled transition.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np
import torch
import zenoh

from common import protocol
from common.config import RunConfig
from common.protocol import ACT_DIM, OBS_DIM
from common.service import RateMeter, ServiceShell, StatsBoard, atomic_write
from services.learner.ddpg import DDPG, DDPGConfig

log = logging.getLogger(__name__)

_DONE = object()


class PrefetchSampler:
    """Keeps `depth` sample queries in flight; decoded replies land in a queue for the update loop."""

    def __init__(self, shell: ServiceShell, batch_size: int, depth: int, batches_per_query: int = 1,
                 timeout_s: float = 2.0):
        self.shell = shell
        self.batch_size = batch_size
        self.depth = depth
        # One query may carry k uniform batches (k * batch_size rows drawn with replacement, split
        # in k): the same distribution as k queries, at a k-th of the round trips.
        self.batches_per_query = batches_per_query
        self.timeout_s = timeout_s
        self.ready: queue.Queue = queue.Queue()
        self._pending: list[protocol.TransitionBatch] = []
        self.in_flight = 0
        self.not_ready = 0
        self._ids = itertools.count()
        self._querier = shell.session.declare_querier(shell.keys.replay_sample, timeout=timeout_s)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            self.shell.reject("sample reply", RuntimeError(reply.err.payload.to_bytes()[:200]))
            return
        try:
            msg = protocol.decode_sample_reply(reply.ok.payload.to_bytes(), OBS_DIM, ACT_DIM)
        except protocol.ProtocolError as exc:
            self.shell.reject("sample reply", exc)
            return
        self.ready.put(msg)

    def fill(self) -> None:
        while self.in_flight < self.depth:
            payload = protocol.encode_sample_request(self.batch_size * self.batches_per_query, next(self._ids))
            self.in_flight += 1
            # indirect=False: run on Zenoh's thread (decode + put, never blocking) instead of a new
            # Python thread per query.
            handler = zenoh.handlers.Callback(self._on_reply, lambda: self.ready.put(_DONE), indirect=False)
            self._querier.get(handler=handler, payload=payload)

    def next_batch(self, stop: threading.Event, idle=lambda: None) -> protocol.TransitionBatch | None:
        """The next sampled batch, or None when stopping. While the replay is not ready it backs off
        briefly and calls `idle()` (the server publishes its stats from there)."""
        if self._pending:
            return self._pending.pop()
        while not stop.is_set():
            self.fill()
            try:
                item = self.ready.get(timeout=0.1)
            except queue.Empty:
                idle()
                continue
            if item is _DONE:
                self.in_flight -= 1
            elif item.batch is None:
                self.not_ready += 1
                idle()
                stop.wait(0.02)  # the replay asked us to wait for data
            else:
                b, k = item.batch, self.batches_per_query
                n = self.batch_size
                self._pending = [b.select(slice(i * n, (i + 1) * n)) for i in range(1, min(k, len(b) // n))]
                return b.select(slice(0, n))
        return None

    def close(self) -> None:
        self._querier.undeclare()


class LearnerServer:
    def __init__(self, shell: ServiceShell, ddpg: DDPG, sampler: PrefetchSampler, publish_every: int,
                 checkpoint_file: Path, checkpoint_interval_s: float, log_every: int, tb_dir: Path | None,
                 resume: bool):
        self.shell = shell
        self.ddpg = ddpg
        self.sampler = sampler
        self.publish_every = publish_every
        self.checkpoint_file = checkpoint_file
        self.checkpoint_interval_s = checkpoint_interval_s
        self.log_every = log_every
        self.updates = RateMeter()
        self.version = 0
        self.metrics: dict[str, float] = {}
        self.lag = (0, 0.0, 0)
        self.wait_s = 0.0
        if resume and checkpoint_file.exists():
            self._restore()
        self.updates.total = self.ddpg.updates
        self._latest_weights = b""
        keys = shell.keys
        s = shell.session
        self._pub = s.declare_publisher(keys.weights, congestion_control=zenoh.CongestionControl.DROP)
        self._weights_q = s.declare_queryable(keys.weights, self._on_weights_query)
        self._actor_stats = StatsBoard(s, shell.config.run, services="actor", on_reject=shell.reject)
        self._tb = None
        if tb_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(tb_dir))
        self.publish()

    def _restore(self) -> None:
        # weights_only: a planted checkpoint cannot run code on load
        state = torch.load(self.checkpoint_file, map_location=self.ddpg.device, weights_only=True)
        self.ddpg.load_state_dict(state["ddpg"])
        self.version = int(state["version"])
        log.info("learner resumed from %s: %d updates, version %d", self.checkpoint_file, self.ddpg.updates,
                 self.version)

    def checkpoint(self) -> None:
        state = {"ddpg": self.ddpg.state_dict(), "version": self.version, "time": time.time()}
        atomic_write(self.checkpoint_file, lambda tmp: torch.save(state, tmp))
        log.info("learner checkpoint: %d updates to %s", self.ddpg.updates, self.checkpoint_file)

    def publish(self) -> None:
        self.version = self.ddpg.updates
        self._latest_weights = protocol.encode_weights(self.version, self.ddpg.actor_weights())
        self._pub.put(self._latest_weights)

    def _on_weights_query(self, query) -> None:
        with query:
            if self._latest_weights:
                query.reply(query.key_expr, self._latest_weights)

    def stats(self) -> dict:
        out = {
            "updates": self.ddpg.updates,
            "updates_per_s": self.updates.tick(),
            "policy_version": self.version,
            "lag_min": self.lag[0],
            "lag_mean": self.lag[1],
            "lag_max": self.lag[2],
            "not_ready": self.sampler.not_ready,
            "wait_s": self.wait_s,
            "device": str(self.ddpg.device),
        }
        out.update({k.replace("/", "_"): v for k, v in self.metrics.items()})
        return out

    def _log_tb(self) -> None:
        if self._tb is None:
            return
        step = self.ddpg.updates
        for k, v in self.metrics.items():
            self._tb.add_scalar(k if "/" in k else f"losses/{k}", v, step)
        self._tb.add_scalar("policy_lag/min", self.lag[0], step)
        self._tb.add_scalar("policy_lag/mean", self.lag[1], step)
        self._tb.add_scalar("policy_lag/max", self.lag[2], step)
        self._tb.add_scalar("charts/updates_per_s", self.updates.rate, step)
        actors = list(self._actor_stats.latest().values())
        for key in ("mean_return", "success_rate", "gap_pass_rate"):
            vals = [a[key] for a in actors if isinstance(a.get(key), int | float)]
            if vals:
                self._tb.add_scalar(f"charts/{key}", float(np.mean(vals)), step)
        steps = sum(int(a.get("env_steps", 0)) for a in actors)
        self._tb.add_scalar("charts/env_steps", steps, step)

    def serve(self) -> None:
        last_ckpt = time.monotonic()
        stop = self.shell.stop
        while not stop.is_set():
            t0 = time.perf_counter()
            batch = self.sampler.next_batch(stop, idle=lambda: self.shell.maybe_publish_stats(self.stats))
            self.wait_s += time.perf_counter() - t0
            if batch is None:
                break
            self.metrics = self.ddpg.update(batch)
            self.updates.add(1)
            lag = self.version - batch.policy_version
            self.lag = (int(lag.min()), float(lag.mean()), int(lag.max()))
            if self.ddpg.updates % self.publish_every == 0:
                self.publish()
            if self.ddpg.updates % self.log_every == 0:
                self._log_tb()
            self.shell.maybe_publish_stats(self.stats)
            if self.checkpoint_interval_s > 0 and time.monotonic() - last_ckpt > self.checkpoint_interval_s:
                self.checkpoint()
                last_ckpt = time.monotonic()
        self.publish()
        self.checkpoint()
        self.shell.maybe_publish_stats(self.stats, force=True)
        self.sampler.close()
        if self._tb is not None:
            self._tb.close()


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run the learner until stopped (SIGTERM/SIGINT or a shutdown on the bus)."""
    lc = config.learner
    torch.set_num_threads(lc.torch_threads)
    # Denormal floats (tiny Adam moments late in training) slow CPU math by ~10 %: flush them to 0.
    torch.set_flush_denormal(True)
    ddpg_config = DDPGConfig(
        actor_lr=lc.actor_lr, critic_lr=lc.critic_lr, tau=lc.tau, gamma=lc.gamma,
        critic_weight_decay=lc.critic_weight_decay, batch_size=lc.batch_size, hidden=tuple(lc.hidden),
        algo=lc.algo, policy_noise=lc.policy_noise, noise_clip=lc.noise_clip, policy_delay=lc.policy_delay,
        critic_layer_norm=lc.critic_layer_norm,
    )
    with ServiceShell("learner", service_id, config, connect) as shell:
        ddpg = DDPG(OBS_DIM, ACT_DIM, ddpg_config, device=lc.device, seed=config.seed)
        sampler = PrefetchSampler(shell, lc.batch_size, lc.prefetch, lc.batches_per_query)
        server = LearnerServer(
            shell, ddpg, sampler, publish_every=lc.publish_every, checkpoint_file=config.paths.checkpoint,
            checkpoint_interval_s=lc.checkpoint_interval_s, log_every=lc.log_every,
            tb_dir=config.paths.tb("learner"), resume=resume,
        )
        server.serve()
