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
from collections import deque

import gymnasium as gym
import numpy as np
import torch
import zenoh

from common import protocol
from common.config import RunConfig
from common.nets.policy import Actor, load_actor_weights
from common.nets.vae import DepthEncoder
from common.protocol import ACT_DIM, OBS_DIM, TransitionBatch
from common.service import RateMeter, ServiceShell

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


class Noise:
    def __init__(self, kind: str, sigma: float, theta: float, n_envs: int, rng: np.random.Generator):
        self.kind, self.sigma, self.theta, self.rng = kind, sigma, theta, rng
        self.state = np.zeros((n_envs, ACT_DIM), np.float32)

    def sample(self, i: int) -> np.ndarray:
        eps = self.rng.normal(0.0, self.sigma, ACT_DIM).astype(np.float32)
        if self.kind == "gaussian":
            return eps
        self.state[i] += -self.theta * self.state[i] + eps
        return self.state[i]

    def reset(self, i: int) -> None:
        self.state[i] = 0.0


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

    def add(self, obs, action, reward, next_obs, terminated, truncated, version, episode_id) -> None:
        b, i = self.buf, self.n
        b.obs[i], b.action[i], b.reward[i], b.next_obs[i] = obs, action, reward, next_obs
        b.terminated[i], b.truncated[i], b.policy_version[i], b.episode_id[i] = (
            terminated, truncated, version, episode_id)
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
    def __init__(self, shell: ServiceShell, actor_index: int, config: RunConfig):
        ac, ec = config.actor, config.env
        self.shell = shell
        self.index = actor_index
        self.rng = np.random.default_rng([config.seed, actor_index])
        kwargs = dict(morphology=ec.morphology, depth_shape=tuple(ec.depth_shape), gap_width=tuple(ec.gap_width))
        self.envs = [gym.make("mac/SqueezeDrone-v0", max_episode_steps=ec.max_episode_steps, **kwargs)
                     for _ in range(ac.envs_per_actor)]
        self.encoder = DepthEncoder.load(ac.vae_path or None)
        if tuple(self.encoder.depth_shape) != tuple(ec.depth_shape):
            raise ValueError(f"the VAE encodes depth {self.encoder.depth_shape}, the env renders {ec.depth_shape}: "
                             "train a VAE for this depth shape (mac vae train) or use the default shape")
        self.actor = Actor(OBS_DIM, ACT_DIM, tuple(config.learner.hidden))
        self.actor.requires_grad_(False)
        self.weights = WeightsClient(shell, {k: tuple(v.shape) for k, v in self.actor.state_dict().items()})
        self.noise = Noise(ac.noise, ac.noise_sigma, ac.ou_theta, len(self.envs), self.rng)
        self.writer = TransitionWriter(shell, shell.id, ac.publish_batch)
        self.publish_interval_s = ac.publish_interval_s
        self.insert_ok = True
        self._flow_sub = shell.session.declare_subscriber(shell.keys.flow, self._on_flow)
        self.steps = RateMeter()
        self.episodes = 0
        self.returns: deque = deque(maxlen=20)
        self.successes: deque = deque(maxlen=20)
        self.gap_passes: deque = deque(maxlen=20)
        self.throttled_s = 0.0
        self._episode_base = (actor_index << 40) | ((int(time.time()) & 0xFFFF) << 24)
        self._episode_counter = 0
        self._seed = config.seed * 10_000 + actor_index * 100

    def _on_flow(self, sample) -> None:
        try:
            ok, _size = protocol.decode_flow(sample.payload.to_bytes())
        except protocol.ProtocolError as exc:
            self.shell.reject("flow", exc)
            return
        self.insert_ok = ok

    def _new_episode_id(self) -> int:
        self._episode_counter += 1
        return self._episode_base + self._episode_counter

    def stats(self) -> dict:
        return {
            "env_steps": self.steps.total,
            "steps_per_s": self.steps.tick(),
            "episodes": self.episodes,
            "mean_return": float(np.mean(self.returns)) if self.returns else None,
            "success_rate": float(np.mean(self.successes)) if self.successes else None,
            "gap_pass_rate": float(np.mean(self.gap_passes)) if self.gap_passes else None,
            "policy_version": self.weights.version,
            "published": self.writer.published,
            "throttled_s": self.throttled_s,
        }

    def serve(self) -> None:
        stop = self.shell.stop
        n = len(self.envs)
        raw = [env.reset(seed=self._seed + i)[0] for i, env in enumerate(self.envs)]
        obs = self.encoder.policy_obs(raw)
        episode_ids = [self._new_episode_id() for _ in range(n)]
        ep_return = np.zeros(n)
        last_flush = time.monotonic()
        while not stop.is_set():
            update = self.weights.take()
            if update is not None:
                load_actor_weights(self.actor, update[1])
                log.debug("actor %s: weights version %d", self.shell.id, update[0])
            if not self.insert_ok:
                t0 = time.perf_counter()
                stop.wait(0.01)
                self.throttled_s += time.perf_counter() - t0
                self.shell.maybe_publish_stats(self.stats)
                continue
            version = self.weights.version
            if version == 0:
                actions = self.rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
            else:
                with torch.inference_mode():
                    actions = self.actor(torch.from_numpy(obs)).numpy()
                actions = np.clip(actions + np.stack([self.noise.sample(i) for i in range(n)]), -1, 1)
            new_raw = []
            for i, env in enumerate(self.envs):
                o, r, term, trunc, info = env.step(actions[i])
                ep_return[i] += r
                new_raw.append((o, r, term, trunc, info))
            next_obs = self.encoder.policy_obs([x[0] for x in new_raw])
            for i, (_, r, term, trunc, info) in enumerate(new_raw):
                self.writer.add(obs[i], actions[i], r, next_obs[i], term, trunc, version, episode_ids[i])
                if self.writer.full():
                    self.writer.flush()
                    last_flush = time.monotonic()
                if term or trunc:
                    self.episodes += 1
                    self.returns.append(ep_return[i])
                    self.successes.append(float(info["is_success"]))
                    self.gap_passes.append(float(info["gap_passed"]))
                    ep_return[i] = 0.0
                    self.noise.reset(i)
                    episode_ids[i] = self._new_episode_id()
                    fresh, _ = self.envs[i].reset()
                    next_obs[i] = self.encoder.policy_obs([fresh])[0]
            obs = next_obs
            self.steps.add(n)
            if time.monotonic() - last_flush > self.publish_interval_s:
                self.writer.flush()
                last_flush = time.monotonic()
            self.shell.maybe_publish_stats(self.stats)
        self.writer.flush()
        self.shell.maybe_publish_stats(self.stats, force=True)
        # Zenoh has no flush: give the last (BLOCK) batch a moment to leave before the session closes.
        time.sleep(0.3)
        for env in self.envs:
            env.close()


def run(config: RunConfig, connect: list[str], service_id: str = "0", resume: bool = False) -> None:
    """Run one actor until stopped. `service_id` is its index ("0", "1", ...)."""
    del resume  # actors keep no state of their own: weights come from the learner
    torch.set_num_threads(config.actor.torch_threads)
    with ServiceShell("actor", service_id, config, connect) as shell:
        ActorServer(shell, int(service_id), config).serve()
