"""The pure actor core: vectorised envs, frozen encoder, policy, exploration noise, n-step
transition assembly and episode statistics. No Zenoh, no threads: the service shell feeds it weights
and takes its rows.

    core = ActorCore(envs, obs_fn, actor_net, noise, rng, n_step=3, gamma=0.99, episode_base=...)
    core.reset(seeds)
    while running:
        core.load_weights(version, tensors)     # when new weights arrived (optional)
        batch = core.step()                     # one step of every env -> TransitionBatch (maybe empty)

Before the first weights (version 0) it acts uniformly at random. Actions are the actor's output
plus noise, clipped to [-1, 1]. A row's `policy_version` is the version that chose its first action.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
import torch

from common.agent.adder import NStepAssembler, rows_to_batch
from common.agent.types import ACT_DIM, TransitionBatch
from common.nets.policy import load_actor_weights


class Noise:
    """Gaussian N(0, sigma) per action dimension, or Ornstein-Uhlenbeck (theta, same sigma) per env."""

    def __init__(self, kind: str, sigma: float, theta: float, n_envs: int, rng: np.random.Generator):
        if kind not in ("gaussian", "ou"):
            raise ValueError(f"noise kind must be gaussian or ou, got {kind!r}")
        self.kind, self.sigma, self.theta, self.rng = kind, sigma, theta, rng
        self.state = np.zeros((n_envs, ACT_DIM), np.float32)

    def sample(self) -> np.ndarray:
        """(n_envs, ACT_DIM) noise for one step of every env."""
        eps = self.rng.normal(0.0, self.sigma, self.state.shape).astype(np.float32)
        if self.kind == "gaussian":
            return eps
        self.state += -self.theta * self.state + eps
        return self.state.copy()

    def reset(self, i: int) -> None:
        self.state[i] = 0.0


class ActorCore:
    def __init__(self, envs: Sequence, obs_fn: Callable[[list], np.ndarray], actor: torch.nn.Module,
                 noise: Noise, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.95,
                 episode_base: int = 0, stats_window: int = 20):
        if not envs:
            raise ValueError("ActorCore needs at least one env")
        self.envs = list(envs)
        self.obs_fn = obs_fn  # raw observations (list) -> policy inputs (n, obs_dim) float32
        self.actor = actor.requires_grad_(False)
        self.noise, self.rng = noise, rng
        self.nstep = NStepAssembler(len(self.envs), n_step, gamma)
        self.version = 0
        self.env_steps = 0
        self.episodes = 0
        self.returns: deque = deque(maxlen=stats_window)
        self.successes: deque = deque(maxlen=stats_window)
        self.gap_passes: deque = deque(maxlen=stats_window)
        self._episode_base = episode_base
        self._episode_counter = 0
        n = len(self.envs)
        self._ep_return = np.zeros(n)
        self._episode_ids = np.zeros(n, np.int64)
        self._versions: list[deque] = [deque() for _ in range(n)]  # version of each pending step
        self.obs: np.ndarray | None = None

    def _new_episode_id(self) -> int:
        self._episode_counter += 1
        return self._episode_base + self._episode_counter

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        raw = [env.reset(seed=None if seeds is None else int(seeds[i]))[0] for i, env in enumerate(self.envs)]
        self.obs = self.obs_fn(raw)
        for i in range(len(self.envs)):
            self._episode_ids[i] = self._new_episode_id()

    def load_weights(self, version: int, tensors) -> None:
        load_actor_weights(self.actor, tensors)
        self.version = int(version)

    def actions(self) -> np.ndarray:
        n = len(self.envs)
        if self.version == 0:
            return self.rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
        with torch.inference_mode():
            a = self.actor(torch.from_numpy(self.obs)).numpy()
        return np.clip(a + self.noise.sample(), -1.0, 1.0).astype(np.float32)

    def step(self) -> TransitionBatch:
        """One step of every env; returns the transition rows completed by it (possibly none)."""
        if self.obs is None:
            raise RuntimeError("call reset() before step()")
        actions = self.actions()
        results = [env.step(actions[i]) for i, env in enumerate(self.envs)]
        next_obs = self.obs_fn([r[0] for r in results])
        rows, versions, episode_ids = [], [], []
        for i, (_, r, term, trunc, info) in enumerate(results):
            self._ep_return[i] += r
            self._versions[i].append(self.version)
            done = self.nstep.add(i, self.obs[i], actions[i], r, next_obs[i].copy(), term, trunc)  # reset reuses it
            for row in done:
                rows.append(row)
                versions.append(self._versions[i].popleft())
                episode_ids.append(self._episode_ids[i])
            if term or trunc:
                self.episodes += 1
                self.returns.append(float(self._ep_return[i]))
                self.successes.append(float(info["is_success"]))
                self.gap_passes.append(float(info["gap_passed"]))
                self._ep_return[i] = 0.0
                self.noise.reset(i)
                self._episode_ids[i] = self._new_episode_id()
                fresh, _ = self.envs[i].reset()
                next_obs[i] = self.obs_fn([fresh])[0]
        self.obs = next_obs
        self.env_steps += len(self.envs)
        return rows_to_batch(rows, self.obs.shape[1], ACT_DIM, versions, episode_ids)

    def stats(self) -> dict:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "mean_return": float(np.mean(self.returns)) if self.returns else None,
            "success_rate": float(np.mean(self.successes)) if self.successes else None,
            "gap_pass_rate": float(np.mean(self.gap_passes)) if self.gap_passes else None,
            "policy_version": self.version,
        }

    def close(self) -> None:
        for env in self.envs:
            env.close()

