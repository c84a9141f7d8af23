"""Actor service: envs + frozen depth encoder + the latest actor weights + exploration noise.

Calling loop (one process, `envs_per_actor` envs stepped in turn)::

    obs -> [VAE latent (64), xi] -> actor(obs) + noise -> env.step -> transition -> batch -> put

Before the first weights arrive it acts uniformly at random (warm-up, version 0). Weights arrive
on a subscriber and are swapped in between steps: the env loop never waits for them (latest wins).
Exploration noise: Gaussian N(0, sigma) per action dimension (default sigma 0.2 in [-1, 1] units),
or Ornstein-Uhlenbeck (theta 0.15, same sigma) with `actor.noise = "ou"`; actions are clipped.
When the replay raises back-pressure (`replay/flow`), the loop pauses before the next env step.
"""

from __future__ import annotations

import logging
import threading
import time

import gymnasium as gym
import numpy as np
import torch
import zenoh

from common import protocol
from common.config import RunConfig
from common.nets.policy import Actor
from common.nets.vae import DepthEncoder
from common.protocol import ACT_DIM, FIELD_NAMES, OBS_DIM, TransitionBatch
from common.service import RateMeter, ServiceShell
from services.actor.core import ActorCore, Noise

log = logging.getLogger(__name__)


class WeightsClient:
    """Holds the newest weights seen on the bus; `take()` hands them over once, without blocking."""

    def __init__(self, shell: ServiceShell, expected_shapes: dict):
        self.shell = shell
        self.expected = expected_shapes
        self._lock = threading.Lock()
        self._latest: tuple[int, dict] | None = None
        self.version = 0
        self._sub = shell.session.declare_subscriber(shell.keys.weights, self._on_sample)
        shell.session.get(shell.keys.weights, handler=zenoh.handlers.Callback(self._on_reply), timeout=5.0)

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

    def take(self) -> tuple[int, dict] | None:
        with self._lock:
            latest, self._latest = self._latest, None
        if latest is None or latest[0] < self.version or (latest[0] == self.version and self.version > 0):
            return None
        self.version = latest[0]
        return latest


class TransitionWriter:
    """Preallocated rows; `flush` puts them as one message (BLOCK: transitions are never dropped)."""

    def __init__(self, shell: ServiceShell, actor_id: str, rows: int):
        self.actor_id = actor_id
        self.rows = rows
        self.buf = TransitionBatch.zeros(rows, OBS_DIM, ACT_DIM)
        self.n = 0
        self.published = 0
        self._pub = shell.session.declare_publisher(
            shell.keys.transitions(actor_id), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def add_row(self, batch: TransitionBatch, j: int) -> None:
        """Copy row j of `batch` into the next free row."""
        for f in FIELD_NAMES:
            getattr(self.buf, f)[self.n] = getattr(batch, f)[j]
        self.n += 1

    def full(self) -> bool:
        return self.n >= self.rows

    def flush(self) -> None:
        if self.n == 0:
            return
        batch = self.buf.select(slice(0, self.n))
        self._pub.put(protocol.encode_transitions(self.actor_id, batch))
        self.published += self.n
        self.n = 0


class ActorServer:
    """The shell around `ActorCore`: weights from the bus, back-pressure, publishing, stats."""

    def __init__(self, shell: ServiceShell, actor_index: int, config: RunConfig):
        ac, ec = config.actor, config.env
        self.shell = shell
        self.index = actor_index
        rng = np.random.default_rng([config.seed, actor_index])
        envs = [gym.make("mac/SqueezeDrone-v0", **ec.env_kwargs()) for _ in range(ac.envs_per_actor)]
        self.encoder = DepthEncoder.load(ac.vae_path or None)
        if tuple(self.encoder.depth_shape) != tuple(ec.depth_shape):
            raise ValueError(f"the VAE encodes depth {self.encoder.depth_shape}, the env renders {ec.depth_shape}: "
                             "train a VAE for this depth shape (mac vae train) or use the default shape")
        actor = Actor(OBS_DIM, ACT_DIM, tuple(config.learner.hidden))
        self.weights = WeightsClient(shell, {k: tuple(v.shape) for k, v in actor.state_dict().items()})
        episode_base = (actor_index << 40) | ((int(time.time()) & 0xFFFF) << 24)
        self.core = ActorCore(envs, self.encoder.policy_obs, actor,
                              Noise(ac.noise, ac.noise_sigma, ac.ou_theta, len(envs), rng), rng,
                              n_step=ac.n_step, gamma=config.learner.gamma, episode_base=episode_base)
        self.writer = TransitionWriter(shell, shell.id, ac.publish_batch)
        self.publish_interval_s = ac.publish_interval_s
        self.insert_ok = True
        self._flow_sub = shell.session.declare_subscriber(shell.keys.flow, self._on_flow)
        self.steps = RateMeter()
        self.throttled_s = 0.0
        self._seed = config.seed * 10_000 + actor_index * 100

    def _on_flow(self, sample) -> None:
        try:
            ok, _size = protocol.decode_flow(sample.payload.to_bytes())
        except protocol.ProtocolError as exc:
            self.shell.reject("flow", exc)
            return
        self.insert_ok = ok

    def stats(self) -> dict:
        return {
            **self.core.stats(),
            "steps_per_s": self.steps.tick(),
            "published": self.writer.published,
            "throttled_s": self.throttled_s,
        }

    def serve(self) -> None:
        stop = self.shell.stop
        core = self.core
        core.reset([self._seed + i for i in range(len(core.envs))])
        last_flush = time.monotonic()
        while not stop.is_set():
            update = self.weights.take()
            if update is not None:
                core.load_weights(*update)
                log.debug("actor %s: weights version %d", self.shell.id, update[0])
            if not self.insert_ok:
                t0 = time.perf_counter()
                stop.wait(0.01)
                self.throttled_s += time.perf_counter() - t0
                self.shell.maybe_publish_stats(self.stats)
                continue
            batch = core.step()
            self.steps.add(len(core.envs))
            for i in range(len(batch)):
                self.writer.add_row(batch, i)
                if self.writer.full():
                    self.writer.flush()
                    last_flush = time.monotonic()
            if time.monotonic() - last_flush > self.publish_interval_s:
                self.writer.flush()
                last_flush = time.monotonic()
            self.shell.maybe_publish_stats(self.stats)
        self.writer.flush()
        self.shell.maybe_publish_stats(self.stats, force=True)
        # Zenoh has no flush: give the last (BLOCK) batch a moment to leave before the session closes.
        time.sleep(0.3)
        core.close()


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run one actor until stopped. `service_id` is its index ("0", "1", ...)."""
    del resume  # actors keep no state of their own: weights come from the learner
    torch.set_num_threads(config.actor.torch_threads)
    with ServiceShell("actor", service_id, config, connect) as shell:
        ActorServer(shell, int(service_id), config).serve()
