"""Distil a privileged teacher into the vision student with DAgger (Ross et al. 2011).

The student is the paper's actor: [frozen VAE latent, xi] -> action. Each round flies
`steps_per_round` env steps (all envs together) with the student acting (the teacher acts in round 0,
and with probability `beta` in later rounds' episodes), labels every visited state with the
teacher's action on the privileged state, adds the pairs to the aggregate data set and refits the
student by regression on all of it. Both policies are deterministic (no exploration noise).

    d = Distiller(teacher_policy, env_kwargs, seed=0, out=Path("runs/s1"))
    d.run(rounds=5, steps_per_round=20_000, progress=cb)   # -> out/student.pt, out/distill.json
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from common.agent.evaluate import evaluate
from common.nets.policy import Actor
from common.nets.policy_file import Policy, save_policy
from common.nets.vae import DepthEncoder
from common.sim.env import PROPRIO_FIELDS

log = logging.getLogger(__name__)


class Distiller:
    def __init__(self, teacher: Policy, env_kwargs: dict, seed: int = 0, out: Path | None = None,
                 hidden: tuple[int, ...] = (400, 300), n_envs: int = 8, vae_path: str | None = None,
                 eval_episodes: int = 30, eval_seed: int = 900_000, lr: float = 1e-3, epochs: int = 8,
                 beta: float = 0.2, proprio: bool = False):
        if teacher.obs_mode != "state":
            raise ValueError(f"the teacher must be a state policy, got obs_mode {teacher.obs_mode!r}")
        self.teacher, self.seed, self.out = teacher, seed, out
        self.env_kwargs = {**env_kwargs, "obs_mode": "depth", "proprio": bool(proprio)}
        self.encoder = DepthEncoder.load(vae_path)
        self.vae_path = vae_path or ""
        obs_dim = self.encoder.latent_dim + 1 + (len(PROPRIO_FIELDS) if proprio else 0)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.student = Actor(obs_dim, 5, hidden)
        self.opt = torch.optim.Adam(self.student.parameters(), lr=lr)
        self.n_envs, self.epochs, self.beta = n_envs, epochs, beta
        self.eval_episodes, self.eval_seed = eval_episodes, eval_seed
        self.rng = np.random.default_rng([seed, 11])
        self.inputs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.history: list[dict] = []
        self.env_steps = 0

    def make_env(self, **overrides) -> gym.Env:
        return gym.make("mac/SqueezeDrone-v0", **{**self.env_kwargs, **overrides})

    @torch.inference_mode()
    def student_act(self, x: np.ndarray) -> np.ndarray:
        return self.student(torch.from_numpy(x)).numpy()

    def collect(self, steps: int, teacher_share: float) -> dict:
        """Fly `steps` env steps; each episode is flown by the teacher with prob. teacher_share."""
        envs = [self.make_env() for _ in range(self.n_envs)]
        raw = [e.reset(seed=int(self.rng.integers(1 << 30)))[0] for e in envs]
        by_teacher = self.rng.random(len(envs)) < teacher_share
        outcomes = []
        done_steps = 0
        while done_steps < steps:
            x = self.encoder.policy_obs(raw)
            state = np.stack([e.unwrapped.privileged_state() for e in envs])
            label = self.teacher.act(list(state))
            self.inputs.append(x)
            self.labels.append(label)
            act = np.where(by_teacher[:, None], label, self.student_act(x))
            for i, e in enumerate(envs):
                o, _, term, trunc, info = e.step(act[i])
                raw[i] = o
                if term or trunc:
                    outcomes.append(info["is_success"])
                    raw[i], _ = e.reset(seed=int(self.rng.integers(1 << 30)))
                    by_teacher[i] = self.rng.random() < teacher_share
            done_steps += len(envs)
        for e in envs:
            e.close()
        self.env_steps += done_steps
        return {"collected": done_steps, "episodes": len(outcomes),
                "collect_success": float(np.mean(outcomes)) if outcomes else None}

    def fit(self, batch: int = 256) -> float:
        x = torch.from_numpy(np.concatenate(self.inputs))
        y = torch.from_numpy(np.concatenate(self.labels))
        n = len(x)
        loss_sum, count = 0.0, 0
        for _ in range(self.epochs):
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
        def act(obs):
            return self.student_act(self.encoder.policy_obs(obs))
        return evaluate(act, lambda: self.make_env(start_curriculum=0.0), self.eval_episodes, self.eval_seed,
                        n_envs=8).summary()

    def run(self, rounds: int, steps_per_round: int, progress: Callable[[int, dict], None] | None = None) -> dict:
        t0 = time.monotonic()
        for r in range(rounds):
            share = 1.0 if r == 0 else self.beta
            info = self.collect(steps_per_round, share)
            loss = self.fit()
            ev = self.evaluate()
            rec = {"round": r, "env_steps": self.env_steps, "data": int(sum(len(a) for a in self.inputs)),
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
        env = {k: self.env_kwargs[k] for k in ("morphology", "obs_mode", "proprio", "depth_shape")
               if k in self.env_kwargs}
        save_policy(self.out / "student.pt", self.student, "depth", env,
                    {"vae_path": self.vae_path, "env_steps": self.env_steps, "seed": self.seed,
                     "teacher": self.teacher.meta})
        (self.out / "distill.json").write_text(json.dumps(self.history, indent=1))
