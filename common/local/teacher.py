"""The privileged teacher: the local runner on the env's state vector, no rendering, no bus.

Learning is cheap here (a state-mode env step costs about 1 ms), so this is where the task's rules
and the algorithm's levers are tried first. The agent is `[agent]`, the same the service trains.
Calling loop::

    trainer = TeacherTrainer.from_config(config, seed=0, out=Path("runs/t1"))
    trainer.train(progress=callback)     # evaluates on held-out scenes every teacher.eval_every steps
    # -> out/teacher.pt (policy file), out/evals.json, out/curve.json
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from common.agent.evaluate import evaluate
from common.agent.spec import ObsSpec, state_obs
from common.config import AgentConfig, EnvConfig, EvalConfig, RunConfig, TeacherConfig
from common.local.runner import LocalRunner
from common.nets.policy_file import policy_meta, policy_settings, save_policy

log = logging.getLogger(__name__)


class TeacherTrainer:
    def __init__(self, env: EnvConfig, agent: AgentConfig, config: TeacherConfig, eval: EvalConfig,
                 seed: int = 0, out: Path | None = None):
        self.env_config, self.config, self.eval_config, self.seed, self.out = env, config, eval, seed, out
        envs = [env.make(obs_mode="state") for _ in range(config.n_envs)]
        obs_dim = ObsSpec(obs_mode="state", state_gap=env.state_gap).dim
        self.runner = LocalRunner(envs, state_obs, obs_dim, agent, seed=seed)
        self.evals: list[dict] = []
        self.curve: list[dict] = []  # training-episode statistics every `curve_every` env steps
        self.curve_every = 2_000

    @classmethod
    def from_config(cls, config: RunConfig, seed: int = 0, out: Path | None = None) -> TeacherTrainer:
        return cls(config.env, config.agent, config.teacher, config.eval, seed=seed, out=out)

    @property
    def steps(self) -> int:
        return self.runner.env_steps

    @property
    def episodes(self) -> int:
        return self.runner.core.episodes

    @property
    def buffer(self):
        return self.runner.buffer

    @property
    def ddpg(self):
        return self.runner.learner

    def evaluate(self, episodes: int | None = None) -> dict:
        e = self.eval_config
        actor = self.runner.learner.actor

        @torch.inference_mode()
        def act(obs: list) -> np.ndarray:
            return actor(torch.from_numpy(state_obs(obs))).numpy()

        limit = {"max_episode_steps": e.max_episode_steps} if e.max_episode_steps else {}
        result = evaluate(act, lambda: self.env_config.make(obs_mode="state", start_curriculum=0.0, **limit),
                          episodes or e.episodes, e.seed, n_envs=e.n_envs)
        return result.summary()

    def train(self, progress: Callable[[int, dict], None] | None = None) -> dict:
        c = self.config
        torch.set_num_threads(c.torch_threads)
        runner = self.runner
        runner.reset()
        t0 = time.monotonic()
        next_eval, next_curve = c.eval_every, self.curve_every
        while runner.env_steps < c.steps:
            runner.step()
            if runner.env_steps >= next_curve:
                next_curve += self.curve_every
                self.curve.append({"steps": self.steps, "episodes": self.episodes, **self.train_stats()})
            if runner.env_steps >= next_eval or runner.env_steps >= c.steps:
                next_eval += c.eval_every
                ev = {"steps": self.steps, "episodes": self.episodes, "wall_s": time.monotonic() - t0,
                      **self.train_stats(), **{f"q/{k}": v for k, v in runner.metrics.items()},
                      "eval": self.evaluate()}
                self.evals.append(ev)
                log.info("teacher %d steps: held-out success %.2f gap %.2f coll %.2f | train success %.2f ret %.1f",
                         self.steps, ev["eval"]["success_rate"], ev["eval"]["gap_pass_rate"],
                         ev["eval"]["collision_rate"], ev["train_success"], ev["train_return"])
                self.save()
            if progress is not None:
                progress(self.steps, self.train_stats())
        return self.evals[-1] if self.evals else {}

    def train_stats(self) -> dict:
        st = self.runner.core.stats()
        if st["mean_return"] is None:  # no episode of the policy's has ended yet (demonstrations do not count)
            return {"train_return": 0.0, "train_success": 0.0, "train_gap": 0.0}
        return {"train_return": st["mean_return"], "train_success": st["success_rate"],
                "train_gap": st["gap_pass_rate"]}

    def save(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        save_policy(self.out / "teacher.pt", self.runner.learner.actor, "state",
                    policy_settings(self.env_config, "state"),
                    policy_meta("local", self.seed, self.steps, updates=self.runner.learner.updates))
        (self.out / "evals.json").write_text(json.dumps(self.evals, indent=1))
        (self.out / "curve.json").write_text(json.dumps(self.curve))
