"""The pure actor core, shared by both runners: vectorised envs, observation function, a policy read from a
variable source, exploration noise, n-step transition assembly and episode statistics. No Zenoh, no
threads, no files: the runner feeds it weights (or lets it read the learner's own net) and takes its rows.

    core = ActorCore(envs, obs_fn, policy, noise, rng, n_step=3, gamma=0.99, warmup_steps=5000)
    core.reset(seeds)
    while running:
        batch = core.step()          # one step of every env -> TransitionBatch (maybe empty)

`policy` is a variable source: `policy.version` (0 until the first weights) and `policy.act(obs) -> actions`.
The distributed runner gives it a `NetPolicy` (the actor's own copy of the net, loaded from broadcast
weights); the local runner a `LearnerPolicy` (the learner's online actor, read under inference mode and
never modified). Before the first weights (version 0), and for the first `warmup_steps` env steps, the
core acts uniformly at random. Actions are the policy's output plus noise, clipped to [-1, 1]. A row's
`policy_version` is the version that chose its first action.

With `state_fn` (asymmetric actor-critic), every row also carries the env's privileged state at its obs and at
its next obs: `state_fn(envs) -> (n, state_dim)` is read after every reset and step, beside `obs_fn`.

Demonstrations (`demo_episodes` N > 0): each env's first N episodes are flown by a scripted pilot instead
(`pilot_fn(env) -> pilot`, `pilot.act() -> action`; default `ScriptedPilot.for_env`, which reads the raw env's
privileged scene and squeezes only a squeezable body), with the exploration noise on top if `demo_noise`. Their
rows go out like every other row (same n-step assembly, same fields) with `policy_version` `DEMO_VERSION` (-1).
Demo steps count as env steps (warm-up included); demo episodes count in `episodes` and in the `demo_*` stats,
not in the recent-episode means, which stay the policy's own.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch

from common.agent.adder import NStepAssembler, rows_to_batch
from common.agent.types import ACT_DIM, DEMO_VERSION, TransitionBatch
from common.nets.policy import Actor, load_actor_weights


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


class Policy(Protocol):
    """A variable source: the version of the weights it acts with (0: none yet) and a deterministic policy."""

    version: int

    def act(self, obs: np.ndarray) -> np.ndarray: ...


class Pilot(Protocol):
    """A demonstrator bound to one env (`ScriptedPilot`): the action for the env's state now, read from the env."""

    def act(self) -> np.ndarray: ...


class NetPolicy:
    """An actor net of its own (the distributed actor's copy), loaded from broadcast weights."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        self.net = Actor(obs_dim, act_dim, tuple(hidden)).requires_grad_(False)
        self.version = 0

    def load(self, version: int, tensors) -> None:
        load_actor_weights(self.net, tensors)
        self.version = int(version)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.net(torch.from_numpy(obs)).numpy()


class LearnerPolicy:
    """The local runner's source: the learner's online actor as it is now (version = updates done)."""

    def __init__(self, learner):
        self.learner = learner

    @property
    def version(self) -> int:
        return self.learner.updates

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.learner.actor(torch.from_numpy(obs)).numpy()


class ActorCore:
    def __init__(self, envs: Sequence, obs_fn: Callable[[list], np.ndarray], policy: Policy,
                 noise: Noise | None, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.95,
                 warmup_steps: int = 0, episode_base: int = 0, stats_window: int = 20,
                 state_fn: Callable[[Sequence], np.ndarray] | None = None, demo_episodes: int = 0,
                 demo_noise: bool = False, pilot_fn: Callable[[object], Pilot] | None = None):
        if not envs:
            raise ValueError("ActorCore needs at least one env")
        if demo_episodes < 0:
            raise ValueError(f"demo_episodes: expected >= 0 episodes per env, got {demo_episodes}")
        self.envs = list(envs)
        self.obs_fn = obs_fn  # raw observations (list) -> policy inputs (n, obs_dim) float32
        self.state_fn = state_fn  # envs -> their privileged states (n, state_dim) float32, or None
        self.state: np.ndarray | None = None
        self.policy = policy
        self.noise, self.rng = noise, rng  # noise None: the policy's actions as they are
        self.warmup_steps = int(warmup_steps)
        self.nstep = NStepAssembler(len(self.envs), n_step, gamma)
        self.env_steps = 0
        self.episodes = 0
        # (return, is_success, gap_passed, outcome) of the last `stats_window` episodes
        self.recent: deque = deque(maxlen=stats_window)
        self._episode_base = episode_base
        self._episode_counter = 0
        n = len(self.envs)
        self._ep_return = np.zeros(n)
        self.episode_ids = np.zeros(n, np.int64)
        self._versions: list[deque] = [deque() for _ in range(n)]  # version of each pending step
        self.obs: np.ndarray | None = None
        self.demo_episodes, self.demo_noise = int(demo_episodes), bool(demo_noise)
        self._pilots: list[Pilot] = []
        if self.demo_episodes:
            if pilot_fn is None:
                from common.sim.scripted import ScriptedPilot  # only demonstrations need the simulator's pilot

                pilot_fn = ScriptedPilot.for_env
            self._pilots = [pilot_fn(env) for env in self.envs]
        self._demos_begun = np.zeros(n, np.int64)  # demonstration episodes begun, per env
        self.demo = np.zeros(n, bool)  # whether env i's current episode is a demonstration
        self.demo_steps = 0  # env steps the pilot flew
        self.demos = 0  # demonstration episodes ended
        self.demo_successes = 0

    @property
    def version(self) -> int:
        return self.policy.version

    def _ramped_envs(self) -> list:
        """The envs (under Gymnasium's wrappers) that have an energy term's ramp; a pure core's fakes have none."""
        inner = [getattr(env, "unwrapped", env) for env in self.envs]
        return [e for e in inner if hasattr(e, "count_earlier_steps")]

    def catch_up_env_steps(self, steps_per_env: int) -> int:
        """Count `steps_per_env` steps per env that the run made before this core's envs began (a resumed run, a
        restarted actor) as theirs too, so the energy term's ramp goes on from where the run is instead of from 0.
        Call it once. Returns the envs moved on."""
        if steps_per_env <= 0:
            return 0
        envs = self._ramped_envs()
        for env in envs:
            env.count_earlier_steps(steps_per_env)
        return len(envs)

    def _new_episode_id(self) -> int:
        self._episode_counter += 1
        return self._episode_base + self._episode_counter

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        """Start a new episode in every env (scene seeds `seeds`, or the envs' own streams); pending rows dropped."""
        n = len(self.envs)
        self.nstep = NStepAssembler(n, self.nstep.n, self.nstep.gamma)
        self._versions = [deque() for _ in range(n)]
        self._ep_return[:] = 0.0
        raw = [env.reset(seed=None if seeds is None else int(seeds[i]))[0] for i, env in enumerate(self.envs)]
        self.obs = self.obs_fn(raw)
        if self.state_fn is not None:
            self.state = self.state_fn(self.envs)
        for i in range(n):
            self._begin_episode(i)

    def _begin_episode(self, i: int) -> None:
        """Env i has just been reset: a new episode id, fresh noise, and whether the pilot flies this one."""
        self.episode_ids[i] = self._new_episode_id()
        if self.noise is not None:
            self.noise.reset(i)
        self.demo[i] = self._demos_begun[i] < self.demo_episodes
        self._demos_begun[i] += int(self.demo[i])

    def actions(self) -> np.ndarray:
        """Every env's action now: uniform in warm-up (or before the first weights), else the policy's plus noise;
        in a demonstration episode the pilot's (plus the noise with `demo_noise`). Clipped to [-1, 1]."""
        n = len(self.envs)
        noise = None
        if self.policy.version == 0 or self.env_steps < self.warmup_steps:
            a = self.rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
        else:
            a = self.policy.act(self.obs)
            if self.noise is not None:
                noise = self.noise.sample()
                a = a + noise
        if self.demo.any():
            a = np.array(a, np.float32)  # a copy: the policy's own output stays as it was
            if self.demo_noise and self.noise is not None and noise is None:
                noise = self.noise.sample()
            for i in np.flatnonzero(self.demo):
                a[i] = self._pilots[i].act()
                if self.demo_noise and noise is not None:
                    a[i] += noise[i]
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def step(self) -> TransitionBatch:
        """One step of every env; returns the transition rows completed by it (possibly none)."""
        if self.obs is None:
            raise RuntimeError("call reset() before step()")
        actions = self.actions()
        version = self.policy.version
        demo = self.demo.copy()  # the episodes stepped now (a reset below may begin a demonstration)
        results = [env.step(actions[i]) for i, env in enumerate(self.envs)]
        next_obs = self.obs_fn([r[0] for r in results])
        next_state = self.state_fn(self.envs) if self.state_fn is not None else None
        rows, versions, episode_ids = [], [], []
        for i, (_, r, term, trunc, info) in enumerate(results):
            self._ep_return[i] += r
            self._versions[i].append(DEMO_VERSION if demo[i] else version)
            states = (self.state[i], next_state[i].copy()) if next_state is not None else (None, None)
            # (copies: a reset below reuses the rows of next_obs and next_state)
            done = self.nstep.add(i, self.obs[i], actions[i], r, next_obs[i].copy(), term, trunc, *states)
            for row in done:
                rows.append(row)
                versions.append(self._versions[i].popleft())
                episode_ids.append(self.episode_ids[i])
            if term or trunc:
                self.episodes += 1
                if demo[i]:
                    self.demos += 1
                    self.demo_successes += int(bool(info["is_success"]))
                else:
                    self.recent.append((float(self._ep_return[i]), float(info["is_success"]),
                                        float(info["gap_passed"]), info["outcome"]))
                self._ep_return[i] = 0.0
                fresh, _ = self.envs[i].reset()
                self._begin_episode(i)
                next_obs[i] = self.obs_fn([fresh])[0]
                if next_state is not None:
                    next_state[i] = self.state_fn([self.envs[i]])[0]
        self.obs = next_obs
        self.state = next_state
        self.env_steps += len(self.envs)
        self.demo_steps += int(demo.sum())
        return rows_to_batch(rows, self.obs.shape[1], ACT_DIM, versions, episode_ids,
                             0 if next_state is None else next_state.shape[1])

    def stats(self) -> dict:
        """Counters and the means over the policy's last `stats_window` episodes (None before the first), and the
        demonstrations' counters (their success rate None before the first ends)."""
        r = list(self.recent)

        def mean(k: int) -> float | None:
            return float(np.mean([x[k] for x in r])) if r else None

        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "mean_return": mean(0),
            "success_rate": mean(1),
            "gap_pass_rate": mean(2),
            "policy_version": self.policy.version,
            "demo_episodes": self.demos,
            "demo_steps": self.demo_steps,
            "demo_success_rate": self.demo_successes / self.demos if self.demos else None,
            "energy_weight": self.energy_weight(),
        }

    def energy_weight(self) -> float | None:
        """The envs' mean energy-term weight now, on its ramp (None for envs without one)."""
        w = [e.energy_weight_now for e in self._ramped_envs()]
        return float(np.mean(w)) if w else None

    def close(self) -> None:
        for env in self.envs:
            env.close()
