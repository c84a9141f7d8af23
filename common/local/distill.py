"""Distil a privileged teacher into the vision student with DAgger (Ross et al. 2011), on the actor core.

The student is the paper's actor: [frozen VAE latent, xi] (+ proprioception) -> action. Each round flies
`steps_per_round` env steps (all envs together) through the same `ActorCore` the service's actors use,
with a `DaggerPolicy` as its variable source: the student acts (the teacher flies round 0, and each later
episode with probability `beta`), and every visited state is labelled with the teacher's action on the
privileged state. The pairs join the aggregate data set and the student is refitted by regression on all
of it. Both policies are deterministic (no exploration noise). DAgger flies the normal start (no curriculum),
where the student is tested.

    d = Distiller.from_config(config, teacher_policy, seed=0, out=Path("runs/s1"))
    d.run(progress=cb)   # config.distill.rounds rounds -> out/student.pt, out/distill.json
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from common.agent.actor import ActorCore
from common.agent.evaluate import evaluate
from common.agent.spec import ObsSpec
from common.agent.types import ACT_DIM
from common.config import DistillConfig, EnvConfig, EvalConfig, RunConfig
from common.nets.policy import Actor
from common.nets.policy_file import Policy, policy_meta, policy_settings, save_policy
from common.nets.vae import DepthEncoder

log = logging.getLogger(__name__)


class DaggerPolicy:
    """The actor core's variable source during collection: per episode, teacher or student; labels every state."""

    version = 1  # never the core's "no weights yet": it always acts with this policy

    def __init__(self, teacher: Policy, student: Actor, envs: list, rng: np.random.Generator):
        self.teacher, self.student, self.envs, self.rng = teacher, student, envs, rng
        self.teacher_share = 1.0
        self.core: ActorCore | None = None  # set by the Distiller: episode ids say when an episode began
        self._flown_by: dict[int, bool] = {}  # env -> teacher flies its current episode
        self._episode: np.ndarray | None = None
        self.inputs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def _by_teacher(self) -> np.ndarray:
        ids = self.core.episode_ids
        for i, eid in enumerate(ids):
            if self._episode is None or self._episode[i] != eid:
                self._flown_by[i] = bool(self.rng.random() < self.teacher_share)
        self._episode = ids.copy()
        return np.array([self._flown_by[i] for i in range(len(ids))])

    def act(self, obs: np.ndarray) -> np.ndarray:
        gap = bool(self.teacher.env.get("state_gap", False))  # the teacher's input, whatever the envs' obs mode
        label = self.teacher.act([e.unwrapped.privileged_state(state_gap=gap) for e in self.envs])
        self.inputs.append(obs.copy())
        self.labels.append(label)
        with torch.inference_mode():
            mine = self.student(torch.from_numpy(obs)).numpy()
        return np.where(self._by_teacher()[:, None], label, mine)


class Distiller:
    def __init__(self, teacher: Policy, env: EnvConfig, config: DistillConfig, eval: EvalConfig, seed: int = 0,
                 out: Path | None = None, vae_path: str | None = None):
        if teacher.obs_mode != "state":
            raise ValueError(f"the teacher must be a state policy, got obs_mode {teacher.obs_mode!r}")
        self.teacher, self.config, self.eval_config, self.seed, self.out = teacher, config, eval, seed, out
        self.env_config = dataclasses.replace(env, obs_mode="depth", proprio=config.proprio)
        self.encoder = DepthEncoder.load(vae_path)
        self.vae_path = vae_path or ""
        spec = ObsSpec.of(self.env_config, self.encoder.latent_dim)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.student = Actor(spec.dim, ACT_DIM, config.student_hidden)
        self.opt = torch.optim.Adam(self.student.parameters(), lr=config.lr)
        self.rng = np.random.default_rng([seed, 11])
        envs = [self.make_env() for _ in range(config.n_envs)]
        self.source = DaggerPolicy(teacher, self.student, envs, self.rng)
        self.core = ActorCore(envs, self.encoder.policy_obs, self.source, None, self.rng)
        self.source.core = self.core
        self.history: list[dict] = []

    @classmethod
    def from_config(cls, config: RunConfig, teacher: Policy, seed: int = 0, out: Path | None = None) -> Distiller:
        return cls(teacher, config.env, config.distill, config.eval, seed=seed, out=out,
                   vae_path=config.actor.vae_path or None)

    @property
    def env_steps(self) -> int:
        return self.core.env_steps

    @property
    def inputs(self) -> list[np.ndarray]:
        return self.source.inputs

    def make_env(self, **overrides):
        return self.env_config.make(**{"start_curriculum": 0.0, **overrides})

    def collect(self, steps: int, teacher_share: float) -> dict:
        """Fly `steps` env steps; each episode is flown by the teacher with prob. teacher_share."""
        self.source.teacher_share = teacher_share
        self.source._episode = None  # every env draws who flies again
        self.core.reset([int(self.rng.integers(1 << 30)) for _ in self.core.envs])
        episodes_before, start = self.core.episodes, self.core.env_steps
        while self.core.env_steps - start < steps:
            self.core.step()
        done = self.core.episodes - episodes_before
        recent = list(self.core.recent)[-done:] if done else []
        return {"collected": self.core.env_steps - start, "episodes": done,
                "collect_success": float(np.mean([r[1] for r in recent])) if recent else None}

    def fit(self, batch: int = 256) -> float:
        x = torch.from_numpy(np.concatenate(self.source.inputs))
        y = torch.from_numpy(np.concatenate(self.source.labels))
        n = len(x)
        loss_sum, count = 0.0, 0
        for _ in range(self.config.epochs):
            perm = torch.from_numpy(self.rng.permutation(n))
            for k in range(0, n, batch):
                idx = perm[k: k + batch]
                loss = (self.student(x[idx]) - y[idx]).square().mean()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                loss_sum, count = loss_sum + loss.item() * len(idx), count + len(idx)
        return loss_sum / max(count, 1)

    def evaluate(self) -> dict:
        e = self.eval_config

        @torch.inference_mode()
        def act(obs):
            return self.student(torch.from_numpy(self.encoder.policy_obs(obs))).numpy()

        limit = {"max_episode_steps": e.max_episode_steps} if e.max_episode_steps else {}
        return evaluate(act, lambda: self.make_env(**limit), e.episodes, e.seed, n_envs=e.n_envs).summary()

    def run(self, rounds: int | None = None, steps_per_round: int | None = None,
            progress: Callable[[int, dict], None] | None = None) -> dict:
        rounds = rounds or self.config.rounds
        steps_per_round = steps_per_round or self.config.steps_per_round
        t0 = time.monotonic()
        for r in range(rounds):
            share = 1.0 if r == 0 else self.config.beta
            info = self.collect(steps_per_round, share)
            loss = self.fit()
            ev = self.evaluate()
            rec = {"round": r, "env_steps": self.env_steps, "data": int(sum(len(a) for a in self.source.inputs)),
                   "loss": loss, "teacher_share": share, "wall_s": time.monotonic() - t0, **info, "eval": ev}
            self.history.append(rec)
            log.info("distill round %d: %d pairs, loss %.4f, held-out success %.2f gap %.2f", r, rec["data"], loss,
                     ev["success_rate"], ev["gap_pass_rate"])
            self.save()
            if progress is not None:
                progress(r + 1, rec)
        return self.history[-1]

    def save(self) -> None:
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        save_policy(self.out / "student.pt", self.student, "depth", policy_settings(self.env_config),
                    policy_meta("local", self.seed, self.env_steps, vae_path=self.vae_path,
                                teacher=self.teacher.meta))
        (self.out / "distill.json").write_text(json.dumps(self.history, indent=1))

    def close(self) -> None:
        self.core.close()
