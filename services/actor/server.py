"""Actor service: envs + frozen depth encoder + the latest actor weights + exploration noise.

Calling loop (one process, `envs_per_actor` envs stepped in turn)::

    obs -> [VAE latent (64), xi] -> actor(obs) + noise -> env.step -> transition -> batch -> put

Before the first weights arrive it acts uniformly at random (warm-up, version 0). Weights arrive
on a subscriber and are swapped in between steps: the env loop never waits for them (latest wins).
Exploration noise: Gaussian N(0, sigma) per action dimension (default sigma 0.2 in [-1, 1] units),
or Ornstein-Uhlenbeck (theta 0.15, same sigma) with `actor.noise = "ou"`; actions are clipped.
When the replay raises back-pressure (`replay/flow`), the loop pauses before the next env step.
With `agent.demo_episodes` N, each env's first N episodes are flown by the scripted pilot (demonstrations, rows
with policy_version -1; see `ActorCore`); a restarted actor flies its N again. Stats count them (`demo_*`).
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import deque

import numpy as np
import torch
import zenoh

from common.agent.actor import ActorCore, NetPolicy, Noise
from common.agent.spec import privileged_states, state_obs
from common.config import RunConfig
from common.nets.vae import DepthEncoder
from common.runtime.priority import lower_own_priority
from common.service import RateMeter, ServiceShell, WeightsClient
from common.wire import protocol
from common.wire.protocol import ACT_DIM, FIELD_NAMES, TransitionBatch

log = logging.getLogger(__name__)


class TransitionWriter:
    """Preallocated rows; `flush` puts them as one numbered message (BLOCK: never dropped by Zenoh).

    Every message carries its place in this actor's stream (`protocol.Stream`). Published messages
    stay in a bounded resend buffer until the replay reports them durable; a restarted replay gets
    them again (`resend`). `full_backlog()` tells the loop to stop stepping meanwhile.
    """

    def __init__(self, shell: ServiceShell, actor_id: str, rows: int, resend_rows: int, obs_dim: int,
                 state_dim: int = 0):
        self.actor_id = actor_id
        self.rows = rows
        self.resend_rows = resend_rows
        self.buf = TransitionBatch.zeros(rows, obs_dim, ACT_DIM, state_dim)
        self.n = 0
        self.published = 0
        self.resent = 0
        self.incarnation = secrets.randbits(62) + 1
        self.seq = 0  # stream index of the next row
        self.backlog: deque[tuple[int, int, bytes, float]] = deque()  # (first_seq, n, payload, sent at)
        self.backlog_rows = 0
        self._pub = shell.session.declare_publisher(
            shell.keys.transitions(actor_id), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def add_rows(self, batch: TransitionBatch, start: int, stop: int) -> int:
        """Copy rows [start, stop) of `batch` into the free rows (as many as fit); returns how many."""
        k = min(stop - start, self.rows - self.n)
        for f in FIELD_NAMES:
            getattr(self.buf, f)[self.n : self.n + k] = getattr(batch, f)[start : start + k]
        self.n += k
        return k

    def full(self) -> bool:
        return self.n >= self.rows

    def full_backlog(self) -> bool:
        return self.backlog_rows >= self.resend_rows

    @property
    def added(self) -> int:
        """Stream index past the last row added: published rows and those waiting in the preallocated ones."""
        return self.seq + self.n

    @property
    def base(self) -> int:
        return self.backlog[0][0] if self.backlog else self.seq

    def flush(self) -> None:
        if self.n == 0:
            return
        batch = self.buf.select(slice(0, self.n))
        payload = protocol.encode_transitions(self.actor_id, batch, protocol.Stream(self.incarnation, self.seq,
                                                                                     self.base))
        self._pub.put(payload)
        self.backlog.append((self.seq, self.n, payload, time.monotonic()))
        self.backlog_rows += self.n
        self.seq += self.n
        self.published += self.n
        self.n = 0

    def acknowledge(self, durable: int) -> None:
        """Forget messages the replay holds durably (every row before `durable`)."""
        while self.backlog and self.backlog[0][0] + self.backlog[0][1] <= durable:
            self.backlog_rows -= self.backlog.popleft()[1]

    def resend(self, received: int) -> int:
        """Publish again every kept message that ends after `received`; returns the rows sent."""
        rows = 0
        now = time.monotonic()
        for i, (first, n, payload, _t) in enumerate(self.backlog):
            if first + n > received:
                self._pub.put(payload)
                self.backlog[i] = (first, n, payload, now)
                rows += n
        self.resent += rows
        return rows

    def oldest_unreceived_age(self, received: int) -> float:
        for first, n, _p, t in self.backlog:
            if first + n > received:
                return time.monotonic() - t
        return 0.0


class ActorServer:
    """The shell around `ActorCore`: weights from the bus, back-pressure, publishing, stats."""

    def __init__(self, shell: ServiceShell, actor_index: int, config: RunConfig):
        ac, ec = config.actor, config.env
        self.shell = shell
        self.index = actor_index
        rng = np.random.default_rng([config.seed, actor_index])
        envs = [ec.make() for _ in range(ac.envs_per_actor)]
        if ec.obs_mode == "state":  # privileged state: no camera, no encoder
            self.encoder = None
            obs_fn = state_obs
        else:
            self.encoder = DepthEncoder.load(ac.vae_path or None)
            if tuple(self.encoder.depth_shape) != tuple(ec.depth_shape):
                raise ValueError(f"the VAE encodes depth {self.encoder.depth_shape}, the env renders "
                                 f"{ec.depth_shape}: train a VAE for this depth shape (mac vae train) or use the "
                                 "default shape")
            obs_fn = self.encoder.policy_obs
        self.obs_dim = config.obs_dim
        ag = config.agent
        self.policy = NetPolicy(self.obs_dim, ACT_DIM, ag.hidden)
        self.weights = WeightsClient(shell, {k: tuple(v.shape) for k, v in self.policy.net.state_dict().items()},
                                     period_s=ac.weights_period_s, pull=ac.weights_pull)
        episode_base = (actor_index << 40) | ((int(time.time()) & 0xFFFF) << 24)
        self.core = ActorCore(envs, obs_fn, self.policy, Noise(ag.noise, ag.noise_sigma, ag.ou_theta, len(envs), rng),
                              rng, n_step=ag.n_step, gamma=ag.gamma, warmup_steps=ag.warmup_steps,
                              episode_base=episode_base, state_fn=privileged_states if config.state_dim else None,
                              demo_episodes=ag.demo_episodes, demo_noise=ag.demo_noise)
        self.writer = TransitionWriter(shell, shell.id, ac.publish_batch, ac.resend_buffer, self.obs_dim,
                                       config.state_dim)
        self.publish_interval_s = ac.publish_interval_s
        self.run_envs = config.actors * ac.envs_per_actor
        self.insert_ok = True
        self._flow_lock = threading.Lock()
        self._flow: protocol.Flow | None = None  # the newest flow message, not yet looked at
        self._replay_epoch = 0
        self._last_resend = 0.0
        self.replay_received = 0
        self.blocked_s = 0.0  # time spent not stepping because the resend buffer was full
        self._flow_sub = shell.session.declare_subscriber(shell.keys.flow, self._on_flow)
        self.steps = RateMeter()
        self.throttled_s = 0.0
        self.max_steps = config.max_steps
        self.run_actors = max(1, config.actors)
        # With --max-steps, the rows this actor may still add (its own stream index): its share of what the run
        # has left, set at each flow message. None until the first one, when the actor does not step.
        self.budget_seq: int | None = None
        self.budget_wait_s = 0.0
        self._seed = config.seed * 10_000 + actor_index * 100

    def _on_flow(self, sample) -> None:
        try:
            flow = protocol.decode_flow_state(sample.payload.to_bytes())
        except protocol.ProtocolError as exc:
            self.shell.reject("flow", exc)
            return
        self.insert_ok = flow.insert_ok
        if flow.pages > 1 and protocol.flow_page(self.writer.actor_id, flow.pages) != flow.page:
            return  # the marks of many actors come in pages: ours is always in the same one
        with self._flow_lock:
            self._flow = flow

    RESEND_AFTER_S = 2.0

    def sync_with_replay(self) -> None:
        """Drop what the replay holds durably; resend what a restarted (or deaf) replay misses."""
        with self._flow_lock:
            flow, self._flow = self._flow, None
        if flow is None:
            return
        w = self.writer
        mark = flow.actors.get(w.actor_id)
        ours = mark is not None and mark.incarnation == w.incarnation
        received = mark.received if ours else w.base
        self.replay_received = received
        if ours:
            w.acknowledge(mark.durable)
        if self.max_steps:
            self.share_budget(flow.inserted, received)
        now = time.monotonic()
        if flow.epoch != self._replay_epoch:
            if self._replay_epoch:
                rows = w.resend(received)
                log.info("actor %s: replay restarted (epoch %x); resent %d transitions from row %d",
                         w.actor_id, flow.epoch, rows, received)
            else:  # the first flow: what the run did before this actor began (a resume, a restart)
                self.catch_up(flow.size)
            self._replay_epoch = flow.epoch
            self._last_resend = now
        elif (received < w.seq and now - self._last_resend > self.RESEND_AFTER_S
              and w.oldest_unreceived_age(received) > self.RESEND_AFTER_S):
            rows = w.resend(received)
            self._last_resend = now
            log.warning("actor %s: the replay did not get rows from %d on; resent %d", w.actor_id, received, rows)

    def share_budget(self, inserted: int, received: int) -> None:
        """--max-steps counts the rows the replay has taken in: what the run has left, less this actor's rows on
        the way, is split evenly over the run's actors until the next flow message (a quarter second), so the run
        stops within a step or two of its budget instead of a stats interval and a shutdown later."""
        mine = self.writer.added
        left = self.max_steps - inserted - max(0, mine - received)
        self.budget_seq = mine + max(0, -(-left // self.run_actors))

    def at_budget(self) -> bool:
        return self.max_steps > 0 and (self.budget_seq is None or self.writer.added >= self.budget_seq)

    def pause(self, seconds: float) -> float:
        """Wait instead of stepping (stats still go out); returns the time waited."""
        t0 = time.perf_counter()
        self.shell.stop.wait(seconds)
        waited = time.perf_counter() - t0
        self.shell.maybe_publish_stats(self.stats)
        return waited

    def catch_up(self, replay_rows: int) -> None:
        """Count the run's env steps before this actor began (the replay's rows, one a step, shared over every
        env of the run) as every env's own, so the energy term's ramp goes on where the run left it. Once, at the
        first flow message (a replay loads its snapshot before it sends any)."""
        per_env = replay_rows // max(1, self.run_envs)
        if per_env and self.core.catch_up_env_steps(per_env):
            log.info("actor %s: the replay holds %d rows: the envs go on from step %d of their ramp", self.shell.id,
                     replay_rows, per_env)

    def stats(self) -> dict:
        return {
            **self.core.stats(),
            "steps_per_s": self.steps.tick(),
            "published": self.writer.published,
            "resent": self.writer.resent,
            "not_durable": self.writer.backlog_rows,
            "blocked_s": self.blocked_s,
            "throttled_s": self.throttled_s,
            "budget_wait_s": self.budget_wait_s,
        }

    def serve(self) -> None:
        stop = self.shell.stop
        core = self.core
        core.reset([self._seed + i for i in range(len(core.envs))])
        last_flush = time.monotonic()
        while not stop.is_set():
            update = self.weights.take()
            if update is not None:
                self.policy.load(*update)
                log.debug("actor %s: weights version %d", self.shell.id, update[0])
            self.sync_with_replay()
            if self.writer.full_backlog():  # the replay has not made our rows durable: wait for it
                self.blocked_s += self.pause(0.02)
                continue
            if not self.insert_ok:
                self.throttled_s += self.pause(0.01)
                continue
            if self.at_budget():  # --max-steps: the run's steps are taken (or not known yet); send what we hold
                self.writer.flush()
                last_flush = time.monotonic()
                self.budget_wait_s += self.pause(0.02)
                continue
            batch = core.step()
            self.steps.add(len(core.envs))
            i = 0
            while i < len(batch):
                i += self.writer.add_rows(batch, i, len(batch))
                if self.writer.full():
                    self.writer.flush()
                    last_flush = time.monotonic()
            if time.monotonic() - last_flush > self.publish_interval_s:
                self.writer.flush()
                last_flush = time.monotonic()
            self.shell.maybe_publish_stats(self.stats)
        self.writer.flush()
        self.shell.maybe_publish_stats(self.stats, force=True)
        # Zenoh has no flush: wait (briefly) until the replay reports our last rows received.
        deadline = time.monotonic() + 2.0
        while self.replay_received < self.writer.seq and time.monotonic() < deadline:
            time.sleep(0.05)
            self.sync_with_replay()
        log.info("actor %s: published %d transitions (%d resent), the replay received %d", self.shell.id,
                 self.writer.published, self.writer.resent, self.replay_received)
        core.close()


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run one actor until stopped. `service_id` is its index ("0", "1", ...)."""
    del resume  # actors keep no state of their own: weights come from the learner
    lower_own_priority(config.actor.nice, f"actor {service_id}")
    torch.set_num_threads(config.actor.torch_threads)
    with ServiceShell("actor", service_id, config, connect) as shell:
        ActorServer(shell, int(service_id), config).serve()
