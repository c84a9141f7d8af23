"""`mac distill`: DAgger-distil a privileged teacher (mac teacher) into the vision student."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

log = logging.getLogger("mac.distill")


def distill(
    teacher: Annotated[Path, typer.Option(help="The teacher's policy file (state policy, from mac teacher).")],
    out: Annotated[Path, typer.Option(help="Folder for student.pt (depth policy), distill.json, config.toml.")],
    config: Annotated[Path | None, typer.Option(help=r"TOML config; its \[env], \[distill] and \[eval] sections "
                                                     "are used.")] = None,
    preset: Annotated[str, typer.Option(help="Task rules: mac (the recommended recipe) or paper.")] = "mac",
    rounds: Annotated[int | None, typer.Option(help="DAgger rounds (round 0 is flown by the teacher); "
                                                    "default distill.rounds.", min=1)] = None,
    steps_per_round: Annotated[int | None, typer.Option(help="Env steps flown per round, all envs together; "
                                                             "default distill.steps_per_round.", min=8)] = None,
    beta: Annotated[float | None, typer.Option(help="Share of episodes the teacher flies in rounds after the "
                                                    "first; default distill.beta.", min=0.0, max=1.0)] = None,
    max_steps: Annotated[int | None, typer.Option(help="Time limit of an episode, in policy steps; default "
                                                       "env.max_episode_steps.", min=1)] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Held-out episodes after each round; default "
                                                           "eval.episodes.", min=1)] = None,
    vae: Annotated[Path | None, typer.Option(help="Depth VAE (default: the shipped one).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of scenes and the student's init.")] = 0,
    proprio: Annotated[bool | None, typer.Option(help="The student also sees body velocity, roll/pitch and its "
                                                      "previous action (a departure from the paper's latent + xi); "
                                                      "default distill.proprio.")] = None,
) -> None:
    """Fly the student, label its states with the teacher's actions, refit; evaluate each round."""
    import torch
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from common.config import ConfigError, load_config, save_config
    from common.local.distill import Distiller
    from common.nets.policy_file import PolicyFileError, load_policy

    torch.set_num_threads(1)  # small nets: more threads only contend with envs and other jobs
    try:
        pol = load_policy(teacher)
    except PolicyFileError as exc:
        raise typer.BadParameter(str(exc), param_hint="--teacher") from exc
    overrides = {"env.morphology": pol.env.get("morphology"), "env.max_episode_steps": max_steps,
                 "distill.rounds": rounds, "distill.steps_per_round": steps_per_round, "distill.beta": beta,
                 "distill.proprio": proprio, "eval.episodes": eval_episodes,
                 "actor.vae_path": str(vae) if vae else None,
                 "seed": seed}
    try:
        cfg = load_config(config, overrides, preset=preset)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    save_config(cfg, out)
    d = Distiller.from_config(cfg, pol, seed=seed, out=out)
    with Progress(TextColumn("[bold]distill[/]"), BarColumn(), TextColumn("round {task.completed}/{task.total}"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn()) as bar:
        task = bar.add_task("distill", total=cfg.distill.rounds, info="")

        def progress(done: int, rec: dict) -> None:
            bar.update(task, completed=done, info=f"held-out success {rec['eval']['success_rate']:.2f}")

        final = d.run(progress=progress)
    typer.echo(json.dumps({"out": str(out), **final["eval"]}))
