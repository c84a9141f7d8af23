"""The experiment's held-out envs and evaluation of a policy file. Every env is built from the run's [env]
section (`EnvConfig.make`: gap width, depth shape, rules), with the body, the policy's input, the normal
start and the plan's time limit put in."""

from __future__ import annotations

from pathlib import Path

from common.agent.evaluate import EvalResult, evaluate
from common.config import RunConfig
from common.local.experiment.plan import ExperimentPlan
from common.nets.policy_file import Policy, load_policy


def heldout_env(cfg: RunConfig, pol: Policy, body: str, max_steps: int, **extra):
    """One env of `cfg.env` for `pol` on `body` (its obs mode and proprioception), normal start, `max_steps`
    limit; `extra` (e.g. render_mode) passed on. A policy trained for another env is refused."""
    kwargs = dict(morphology=body, obs_mode=pol.obs_mode, proprio=bool(pol.env.get("proprio", False)),
                  start_curriculum=0.0, max_episode_steps=max_steps)
    pol.check_env({**cfg.env.env_kwargs(pol.obs_mode), **kwargs})
    return cfg.env.make(**kwargs, **extra)


def evaluate_policy(cfg: RunConfig, path: Path, body: str, plan: ExperimentPlan,
                    keep_trace: bool = False) -> dict | EvalResult:
    """The policy file at `path` on the plan's held-out scenes: the summary (or, with keep_trace, the result)."""
    pol = load_policy(path)
    result = evaluate(pol.act, lambda: heldout_env(cfg, pol, body, plan.eval_max_steps), plan.eval_episodes,
                      plan.eval_seed, n_envs=cfg.eval.n_envs, keep_trace=keep_trace)
    return result if keep_trace else result.summary()
