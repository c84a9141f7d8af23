"""The privileged teacher: TD3 (or DDPG) on the env's state vector, in one process, no rendering, no bus.

Learning is cheap here (a state-mode env step costs about 1 ms), so this is where the task's rules
and the algorithm's levers are tried first. Calling loop::

    trainer = TeacherTrainer(config.env, config.teacher, seed=0, out=Path("runs/t1"))
    trainer.train(progress=callback)     # evaluates on held-out scenes every eval_every steps
    # -> out/teacher.pt (policy file), out/evals.json, out/train.json

Transitions are n-step rows (`common.agent.adder`), stored in the same ring buffer as the replay service's.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from common.agent.adder import NStepAssembler, rows_to_batch
from common.agent.buffer import ReplayBuffer
from common.agent.evaluate import evaluate
from common.agent.learner import DDPG
from common.agent.types import ACT_DIM
from common.config import EnvConfig, TeacherConfig
from common.nets.policy_file import save_policy
from common.sim.env import STATE_DIM

log = logging.getLogger(__name__)


def make_state_env(env: EnvConfig, **overrides) -> gym.Env:
    kwargs = {**env.env_kwargs(obs_mode="state"), **overrides}
    kwargs.pop("depth_shape")
    return gym.make("mac/SqueezeDrone-v0", **kwargs)


class TeacherTrainer:
    def __init__(self, env: EnvConfig, config: TeacherConfig, seed: int = 0, out: Path | None = None):
        self.env_config, self.config, self.seed, self.out = env, config, seed, out
        c = config
        self.ddpg = DDPG(STATE_DIM, ACT_DIM, c.algorithm(), seed=seed)
        self.buffer = ReplayBuffer(c.capacity, STATE_DIM, ACT_DIM)
        self.rng = np.random.default_rng([seed, 7])
        self.envs = [make_state_env(env) for _ in range(c.n_envs)]
        self.nstep = NStepAssembler(c.n_envs, c.n_step, c.gamma)
        self.steps = 0
        self.episodes = 0
        self.recent: deque = deque(maxlen=100)  # (return, success, gap_passed, outcome)
        self.evals: list[dict] = []
        self.curve: list[dict] = []  # training-episode statistics every `curve_every` env steps
        self.curve_every = 2_000

    def policy_env_settings(self) -> dict:
        e = self.envs[0].unwrapped
        return {"morphology": e.morphology, "obs_mode": "state", "policy_hz": 1.0 / (e.timestep * e.n_substeps)}

    def act(self, obs: np.ndarray, noise: bool) -> np.ndarray:
        with torch.inference_mode():
            a = self.ddpg.actor(torch.from_numpy(obs)).numpy()
        if noise:
            a = a + self.rng.normal(0.0, self.config.noise_sigma, a.shape).astype(np.float32)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def evaluate(self, episodes: int | None = None) -> dict:
        c = self.config
        result = evaluate(lambda obs: self.act(np.stack(obs), noise=False),
                          lambda: make_state_env(self.env_config, start_curriculum=0.0),
                          episodes or c.eval_episodes, c.eval_seed, n_envs=8)
        return result.summary()

    def train(self, progress: Callable[[int, dict], None] | None = None) -> dict:
        c = self.config
        torch.set_num_threads(c.torch_threads)
        n = c.n_envs
        obs = np.stack([e.reset(seed=self.seed * 100_000 + i)[0] for i, e in enumerate(self.envs)])
        ep_ret = np.zeros(n)
        update_debt = 0.0
        t0 = time.monotonic()
        next_eval = c.eval_every
        next_curve = self.curve_every
        rows: list = []
        metrics: dict = {}
        while self.steps < c.steps:
            if self.steps < c.warmup_steps:
                actions = self.rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32)
            else:
                actions = self.act(obs, noise=True)
            for i, env in enumerate(self.envs):
                o2, r, term, trunc, info = env.step(actions[i])
                ep_ret[i] += r
                rows += self.nstep.add(i, obs[i].copy(), actions[i], r, o2, term, trunc)  # obs is reused
                if term or trunc:
                    self.episodes += 1
                    self.recent.append((ep_ret[i], info["is_success"], info["gap_passed"], info["outcome"]))
                    ep_ret[i] = 0.0
                    o2, _ = env.reset()
                obs[i] = o2
            self.steps += n
            if rows:
                self.buffer.add(rows_to_batch(rows, STATE_DIM, ACT_DIM))
                rows = []
            if self.steps >= c.warmup_steps and len(self.buffer) >= c.batch_size:
                update_debt += n * c.updates_per_step
                while update_debt >= 1.0:
                    metrics = self.ddpg.update(self.buffer.sample(c.batch_size, self.rng))
                    update_debt -= 1.0
            if self.steps >= next_curve:
                next_curve += self.curve_every
                self.curve.append({"steps": self.steps, "episodes": self.episodes, **self.train_stats()})
            if self.steps >= next_eval or self.steps >= c.steps:
                next_eval += c.eval_every
                ev = {"steps": self.steps, "episodes": self.episodes, "wall_s": time.monotonic() - t0,
                      **self.train_stats(), **{f"q/{k}": v for k, v in metrics.items()}, "eval": self.evaluate()}
                self.evals.append(ev)
                log.info("teacher %d steps: held-out success %.2f gap %.2f coll %.2f | train success %.2f ret %.1f",
                         self.steps, ev["eval"]["success_rate"], ev["eval"]["gap_pass_rate"],
                         ev["eval"]["collision_rate"], ev["train_success"], ev["train_return"])
                self.save()
            if progress is not None:
                progress(self.steps, self.train_stats())
        return self.evals[-1] if self.evals else {}

    def train_stats(self) -> dict:
        if not self.recent:
            return {"train_return": 0.0, "train_success": 0.0, "train_gap": 0.0}
        r = list(self.recent)
        return {"train_return": float(np.mean([x[0] for x in r])), "train_success": float(np.mean([x[1] for x in r])),
                "train_gap": float(np.mean([x[2] for x in r]))}

    def save(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        save_policy(self.out / "teacher.pt", self.ddpg.actor.cpu(), "state", self.policy_env_settings(),
                    {"steps": self.steps, "seed": self.seed})
        (self.out / "evals.json").write_text(json.dumps(self.evals, indent=1))
        (self.out / "curve.json").write_text(json.dumps(self.curve))

