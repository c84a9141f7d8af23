"""The local runner: the agent's parts wired in series, in one process (Acme's `run_experiment`).

    actor core --rows--> buffer <--rate limiter-- learner --(its own online actor)--> actor core

The distributed runner (services/) wires the same parts over Zenoh: the actor core in each actor, the
buffer and rate limiter in the replay, the learner in the learner. Both read `[agent]` only. Loop::

    runner = LocalRunner(envs, obs_fn, obs_dim, config.agent, seed=0)
    runner.reset()
    while runner.env_steps < budget:
        runner.step()                  # one step of every env, then the updates the replay ratio allows

The replay ratio is `agent.samples_per_insert` (sampled transitions per inserted one) in both runners, kept
by the same `RateLimiter`. Here an env step counts as its insert at once (its n-step row follows up to n - 1
steps later, when its window closes), and inserts are never refused (the loop does not block), so the window
is one loop step's worth (`samples_per_insert` x envs) instead of the distributed runner's `error_buffer`:
each step of the envs is followed by exactly the updates it pays for. Counting inserts when rows arrive
instead was measured worse here (held-out teacher success at 80 k steps 0.03, 0.17, 0.03 on seeds 0-2,
against 1.00 and 0.37 on seeds 0 and 2 this way; the runs are otherwise identical bit for bit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.agent.actor import ActorCore, LearnerPolicy, Noise
from common.agent.buffer import ReplayBuffer
from common.agent.learner import DDPG
from common.agent.rate_limiter import RateLimiter
from common.agent.types import ACT_DIM
from common.config import AgentConfig


class LocalRunner:
    def __init__(self, envs: Sequence, obs_fn: Callable[[list], np.ndarray], obs_dim: int, agent: AgentConfig,
                 seed: int = 0, device: str = "cpu", stats_window: int = 100):
        self.agent, self.seed = agent, seed
        self.rng = np.random.default_rng([seed, 7])  # actions, noise and sampling: one stream, in loop order
        self.learner = DDPG(obs_dim, ACT_DIM, agent, device=device, seed=seed)
        self.buffer = ReplayBuffer(agent.capacity, obs_dim, ACT_DIM)
        window = max(1.0, agent.samples_per_insert) * len(envs)  # one step of every env
        self.limiter = RateLimiter(agent.samples_per_insert, agent.min_size_to_sample, window)
        noise = Noise(agent.noise, agent.noise_sigma, agent.ou_theta, len(envs), self.rng)
        self.core = ActorCore(envs, obs_fn, LearnerPolicy(self.learner), noise, self.rng, n_step=agent.n_step,
                              gamma=agent.gamma, warmup_steps=agent.warmup_steps, stats_window=stats_window,
                              demo_episodes=agent.demo_episodes, demo_noise=agent.demo_noise)
        self.metrics: dict[str, float] = {}

    @property
    def env_steps(self) -> int:
        return self.core.env_steps

    def reset(self) -> None:
        """Start every env; env i's first scene is seed * 100 000 + i (training scenes, never evaluation's)."""
        self.core.reset([self.seed * 100_000 + i for i in range(len(self.core.envs))])

    def step(self) -> None:
        batch = self.core.step()
        if len(batch):
            self.buffer.add(batch)
        self.limiter.on_insert(len(self.core.envs))  # one transition per env step, its row now or soon
        n = self.agent.batch_size
        while self.limiter.can_sample(n) and len(self.buffer) >= n:
            self.metrics = self.learner.update(self.buffer.sample(n, self.rng))
            self.limiter.on_sample(n)

    def close(self) -> None:
        self.core.close()
