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
    out: Annotated[Path, typer.Option(help="Folder for student.pt (depth policy) and distill.json.")],
    rounds: Annotated[int, typer.Option(help="DAgger rounds (round 0 is flown by the teacher).", min=1)] = 5,
    steps_per_round: Annotated[int, typer.Option(help="Env steps flown per round, all envs together.",
                                                 min=8)] = 20_000,
    beta: Annotated[float, typer.Option(help="Share of episodes the teacher flies in rounds after the first.",
                                        min=0.0, max=1.0)] = 0.2,
    max_steps: Annotated[int, typer.Option(help="Time limit of an episode, in policy steps.", min=1)] = 400,
    eval_episodes: Annotated[int, typer.Option(help="Held-out episodes after each round.", min=1)] = 30,
    vae: Annotated[Path | None, typer.Option(help="Depth VAE (default: the shipped one).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of scenes and the student's init.")] = 0,
    proprio: Annotated[bool, typer.Option(help="The student also sees body velocity, roll/pitch and its previous "
                                               "action (a departure from the paper's latent + xi).")] = True,
) -> None:
    """Fly the student, label its states with the teacher's actions, refit; evaluate each round."""
    import torch
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from common.local.distill import Distiller
    from common.nets.policy_file import PolicyFileError, load_policy

    torch.set_num_threads(1)  # small nets: more threads only contend with envs and other jobs
    try:
        pol = load_policy(teacher)
    except PolicyFileError as exc:
        raise typer.BadParameter(str(exc), param_hint="--teacher") from exc
    env_kwargs = {"morphology": pol.env.get("morphology", "squeezable"), "max_episode_steps": max_steps}
    d = Distiller(pol, env_kwargs, seed=seed, out=out, vae_path=str(vae) if vae else None,
                  eval_episodes=eval_episodes, beta=beta, proprio=proprio)
    with Progress(TextColumn("[bold]distill[/]"), BarColumn(), TextColumn("round {task.completed}/{task.total}"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn()) as bar:
        task = bar.add_task("distill", total=rounds, info="")

        def progress(done: int, rec: dict) -> None:
            bar.update(task, completed=done, info=f"held-out success {rec['eval']['success_rate']:.2f}")

        final = d.run(rounds, steps_per_round, progress)
    typer.echo(json.dumps({"out": str(out), **final["eval"]}))
