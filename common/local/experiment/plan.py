"""An experiment's plan and the layout of its results folder. Light: no torch, no gymnasium."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from common.sim.registration import MAX_EPISODE_STEPS

if TYPE_CHECKING:
    from common.config import RunConfig


@dataclasses.dataclass(frozen=True)
class ExperimentPlan:
    name: str
    preset: str
    bodies: tuple[str, ...]
    seeds: int
    teacher_steps: int
    distill_rounds: int
    distill_steps: int
    eval_episodes: int
    eval_seed: int
    eval_max_steps: int = MAX_EPISODE_STEPS  # time limit of a held-out episode (the paper's episode length)
    proprio: bool = True  # the student also sees velocity, roll/pitch and its previous action

    def run_names(self) -> list[tuple[str, int]]:
        return [(b, s) for b in self.bodies for s in range(self.seeds)]


def run_folder(out: Path, body: str, seed: int) -> Path:
    """The folder of one run (body, seed) of the experiment in `out`."""
    return Path(out) / "runs" / f"{body}-s{seed}"


def run_config(cfg: RunConfig, plan: ExperimentPlan, body: str) -> RunConfig:
    """The config one run of `body` trains with: the experiment's, with the body and the plan's budgets, held-out
    scenes and student input put in. The in-training evaluations keep [eval]'s time limit (0: the env's own)."""
    r = dataclasses.replace
    return r(cfg, env=r(cfg.env, morphology=body), teacher=r(cfg.teacher, steps=plan.teacher_steps),
             distill=r(cfg.distill, rounds=plan.distill_rounds, steps_per_round=plan.distill_steps,
                       proprio=plan.proprio),
             eval=r(cfg.eval, seed=plan.eval_seed, episodes=plan.eval_episodes))
