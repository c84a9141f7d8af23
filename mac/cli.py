"""`mac`: the front door. Subcommands live in their own modules and are registered here."""

from __future__ import annotations

import logging

import typer

import common.sim  # noqa: F401  (selects EGL before anything imports mujoco)
from mac import (
    bench,
    bench_env,
    certs_cmd,
    chaos_cmd,
    distill_cmd,
    eval_cmd,
    experiment_cmd,
    router_cmd,
    run_cmd,
    sim_cmd,
    status_cmd,
    study_cmd,
    teacher_cmd,
    vae_cmd,
)


def _one_line_errors() -> None:
    """Usage errors as click prints them, the message on one `Error: ...` line (greppable, never wrapped
    inside a box at the terminal's width); help keeps typer's rich layout."""
    from typer import rich_utils

    rich_error = rich_utils.rich_format_error

    def show(exc) -> None:
        if type(exc).__name__ == "NoArgsIsHelpError":  # `mac` alone: the help, as typer shows it
            rich_error(exc)
        else:
            exc.show()

    rich_utils.rich_format_error = show  # typer.core looks it up at each error


_one_line_errors()
app = typer.Typer(
    help="MAC: morphology-aware control of a squeezable quadrotor, trained by distributed DDPG.",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def main(
    log_level: str = typer.Option("INFO", "--log-level", help="Logging level: DEBUG, INFO, WARNING, ERROR."),
) -> None:
    """Train, watch and evaluate squeezable-drone policies."""
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # "no OpenGL_accelerate" is not news


app.command("sim")(sim_cmd.sim)
app.command("eval")(eval_cmd.eval_cmd)
app.command("sweep")(study_cmd.sweep)
app.command("robustness")(study_cmd.robustness)
app.command("teacher")(teacher_cmd.teacher)
app.command("distill")(distill_cmd.distill)
app.command("experiment")(experiment_cmd.experiment)
app.command("bench")(bench.bench)
app.command("bench-env")(bench_env.bench_env)
app.command("up")(run_cmd.up)
app.command("down")(run_cmd.down)
app.command("status")(status_cmd.status)
app.command("config")(run_cmd.show_config)
app.command("certs")(certs_cmd.certs)
app.command("router")(router_cmd.router)
app.command("chaos")(chaos_cmd.chaos)
app.command("supervise", hidden=True)(run_cmd.supervise_cmd)
app.add_typer(vae_cmd.app, name="vae")

if __name__ == "__main__":
    app()
