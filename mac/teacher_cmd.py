"""`mac teacher`: train the privileged-state teacher (TD3 on the env's state vector, no rendering)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

log = logging.getLogger("mac.teacher")


def teacher(
    out: Annotated[Path, typer.Option(help="Folder for teacher.pt (policy file), evals.json, curve.png.")],
    config: Annotated[Path | None, typer.Option(help=r"TOML config; its \[env], \[agent], \[teacher] and \[eval] "
                                                     "sections are used.")] = None,
    preset: Annotated[str, typer.Option(help="Task rules and algorithm: mac (the recommended recipe) or paper "
                                             "(Table 1 and the paper's episode rules).")] = "mac",
    morphology: Annotated[str | None, typer.Option(help="squeezable, fixed or fixed-h.")] = None,
    steps: Annotated[int | None, typer.Option(help="Env steps in all (all envs together).", min=1)] = None,
    seed: Annotated[int, typer.Option(help="Seed of envs, nets and noise.")] = 0,
) -> None:
    """Train a teacher and evaluate it on held-out scenes (normal start) every teacher.eval_every steps."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from common.config import ConfigError, load_config, save_config
    from common.local.teacher import TeacherTrainer

    overrides = {"env.morphology": morphology, "teacher.steps": steps, "seed": seed}
    try:
        cfg = load_config(config, overrides, preset=preset)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc
    save_config(cfg, out)
    trainer = TeacherTrainer.from_config(cfg, seed=seed, out=out)
    with Progress(TextColumn("[bold]teacher[/]"), BarColumn(), TextColumn("{task.completed:,.0f}/{task.total:,.0f}"),
                  TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False) as bar:
        task = bar.add_task("train", total=cfg.teacher.steps, info="")

        def progress(done: int, stats: dict) -> None:
            last = trainer.evals[-1]["eval"]["success_rate"] if trainer.evals else float("nan")
            bar.update(task, completed=done, info=f"train success {stats['train_success']:.2f} "
                       f"return {stats['train_return']:.0f} | held-out success {last:.2f}")

        trainer.train(progress)
    plot_curve(trainer.evals, out / "curve.png", f"teacher ({cfg.env.morphology}, preset {preset})")
    final = trainer.evals[-1]["eval"] if trainer.evals else {}
    typer.echo(json.dumps({"out": str(out), "steps": trainer.steps, **final}))


def plot_curve(evals: list[dict], path: Path, title: str) -> None:
    """Held-out success, gap passage and collision rate against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not evals:
        return
    x = [e["steps"] for e in evals]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key, label in (("success_rate", "success"), ("gap_pass_rate", "gap passed"), ("collision_rate", "collision")):
        ax.plot(x, [e["eval"][key] for e in evals], marker="o", label=label)
    ax.set_xlabel("env steps")
    ax.set_ylabel("held-out rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    log.info("wrote %s", path)
