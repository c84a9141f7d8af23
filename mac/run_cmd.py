"""`mac up` and `mac down`: start a training run (foreground or detached) and stop a detached one."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from common.config import ConfigError, RunConfig, RunPaths, load_config, to_toml
from mac.supervisor import Supervisor, read_state

log = logging.getLogger("mac.run")


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def progress_line(t: dict, max_steps: int) -> str:
    steps = f"{t['env_steps']:,}" + (f"/{max_steps:,}" if max_steps else "")
    return (f"steps {steps}  {t['steps_per_s']:.0f} steps/s  updates {t['updates']:,} "
            f"({t['updates_per_s']:.0f}/s)  return {_fmt(t['mean_return'], '.1f')}  "
            f"success {_fmt(t['success_rate'], '.0%')}  restarts {t['restarts']}")


def resolve_config(config_file: Path | None, resume: bool, overrides: dict, preset: str | None = None) -> RunConfig:
    """Defaults <- --preset <- --config FILE (or, on --resume, the run's saved config) <- CLI overrides."""
    base = config_file
    if resume and base is None:
        probe = load_config(None, overrides)
        saved = probe.paths.config
        if saved.exists():
            base = saved
            preset = None  # the saved config already holds the preset's values
    try:
        return load_config(base, overrides, preset=preset)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc


def supervise(config: RunConfig, config_file: Path, resume: bool, show_progress: bool) -> int:
    """Run the supervisor in this process until max steps or a signal. Returns an exit code."""
    sup = Supervisor(config, config_file, resume)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: sup.stop_requested.set())
    sup.start()
    live = None
    root = logging.getLogger()
    saved_handlers = root.handlers[:]
    if show_progress:
        from rich.console import Console
        from rich.live import Live
        from rich.logging import RichHandler

        console = Console(stderr=True)
        live = Live(console=console, refresh_per_second=2, transient=False)
        # Log records go through the Live console, above the progress line, instead of over it.
        root.handlers = [RichHandler(console=console, show_path=False)]
        live.start()
    started = time.monotonic()
    last_log = 0.0
    try:
        while not sup.stop_requested.wait(0.25):
            sup.check_children()
            if sup.status == "starting" and sup.all_alive():
                sup.status = "running"
                sup.write_state()
                log.info("all %d services alive after %.1f s", len(sup.children), time.monotonic() - started)
            totals = sup.totals()
            line = progress_line(totals, config.max_steps)
            if live is not None:
                live.update(line)
            elif time.monotonic() - last_log > 10.0:
                log.info(line)
                last_log = time.monotonic()
            sup.publish_stats()
            if config.max_steps and totals["env_steps"] >= config.max_steps:
                log.info("reached --max-steps %d; stopping", config.max_steps)
                break
    finally:
        if live is not None:
            live.stop()
            root.handlers = saved_handlers
        sup.stop()
    log.info("run %s stopped: %s", config.run, progress_line(sup.totals(), config.max_steps))
    return 0


def up(
    actors: Annotated[int, typer.Option(help="Number of actor processes.", min=0)] = 4,
    run: Annotated[str | None, typer.Option(help="Run name: Zenoh keys live under mac/<run>/.")] = None,
    run_dir: Annotated[Path | None, typer.Option(help="Folder that holds runs (default: ./runs).")] = None,
    morphology: Annotated[str | None, typer.Option(help="squeezable, fixed (X) or fixed-h (H).")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Stop after this many env steps in all (0: never).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of envs, nets and sampling.")] = None,
    listen: Annotated[str | None, typer.Option(help="Router endpoint (default tcp/127.0.0.1:7447).")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML config file; CLI options override it.")] = None,
    preset: Annotated[str | None, typer.Option(help="Recipe under the config file: paper (Table 1, the paper's "
                                                    "episode rules) or mac (the recommended recipe).")] = None,
    device: Annotated[str | None, typer.Option(help="Learner device: cpu or cuda.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run: checkpoint, replay snapshot, counters.")] = False,
    detach: Annotated[bool, typer.Option(help="Return once every service is alive; stop with mac down.")] = False,
) -> None:
    """Start a training run: a Zenoh router, the replay, the learner and N actors, supervised."""
    overrides = {"actors": actors, "run": run, "run_dir": str(run_dir) if run_dir else None,
                 "env.morphology": morphology, "max_steps": max_steps, "seed": seed, "listen": listen,
                 "learner.device": device}
    cfg = resolve_config(config, resume, overrides, preset)
    state = read_state(cfg.path)
    if state and state.get("status") in ("starting", "running", "stopping") and _pid_alive(state["supervisor_pid"]):
        raise typer.BadParameter(f"run {cfg.run!r} is already up (supervisor pid {state['supervisor_pid']}); "
                                 f"mac down --run {cfg.run} first")
    cfg.path.mkdir(parents=True, exist_ok=True)
    saved = cfg.paths.config
    saved.write_text(to_toml(cfg))
    if not detach:
        raise typer.Exit(supervise(cfg, saved, resume, show_progress=sys.stderr.isatty()))
    cmd = [sys.executable, "-m", "mac.cli", "supervise", "--config-file", str(saved)]
    if resume:
        cmd.append("--resume")
    with open(cfg.paths.supervisor_log, "ab") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    deadline = time.monotonic() + 180.0
    while time.monotonic() < deadline:
        state = read_state(cfg.path)
        if proc.poll() is not None:
            raise typer.Exit(_fail(f"the supervisor exited with {proc.returncode}; see {cfg.paths.supervisor_log}"))
        if state and state.get("supervisor_pid") == proc.pid and state.get("status") == "running":
            typer.echo(f"run {cfg.run} is up: {len(state['services'])} services, router {cfg.listen}, "
                       f"supervisor pid {proc.pid}; watch: mac status --run {cfg.run}; stop: mac down --run {cfg.run}")
            return
        time.sleep(0.2)
    raise typer.Exit(_fail("services did not all come up within 180 s; see the logs in " + str(cfg.paths.logs)))


def show_config(
    config: Annotated[Path | None, typer.Option(help="TOML config file to merge over the defaults.")] = None,
) -> None:
    """Print the effective run config as TOML (a starting point for --config files)."""
    try:
        typer.echo(to_toml(load_config(config)), nl=False)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from exc


def supervise_cmd(
    config_file: Annotated[Path, typer.Option(help="The run's saved config.toml.")],
    resume: Annotated[bool, typer.Option(help="Resume from the run's checkpoint and snapshot.")] = False,
) -> None:
    """Internal: the detached supervisor process that `mac up --detach` starts."""
    cfg = load_config(config_file)
    raise typer.Exit(supervise(cfg, config_file, resume, show_progress=False))


def down(
    run: Annotated[str, typer.Option(help="Run name.")] = "default",
    run_dir: Annotated[Path, typer.Option(help="Folder that holds runs.")] = Path("runs"),
    timeout: Annotated[float, typer.Option(help="Seconds to wait for a graceful stop before killing.")] = 120.0,
) -> None:
    """Stop a detached run gracefully: final checkpoint and snapshot written, no process left behind."""
    path = run_dir / run
    state = read_state(path)
    if state is None:
        raise typer.BadParameter(f"no run state at {path}; is {run!r} a run started with mac up?")
    sup_pid = state.get("supervisor_pid")
    if sup_pid and _pid_alive(sup_pid):
        os.kill(sup_pid, signal.SIGTERM)
        if not _wait_gone([sup_pid], timeout):
            log.error("supervisor %d did not stop in %.0f s; killing it", sup_pid, timeout)
            os.kill(sup_pid, signal.SIGKILL)
    # Children the supervisor could not stop (it was killed, say) are stopped here.
    state = read_state(path) or state
    left = [s["pid"] for s in state["services"].values() if s.get("pid") and _pid_alive(s["pid"])]
    for pid in left:
        os.kill(pid, signal.SIGTERM)
    if left and not _wait_gone(left, timeout):
        for pid in left:
            if _pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
    ckpt = RunPaths(path).checkpoint
    typer.echo(f"run {run} is down; checkpoint: {ckpt if ckpt.exists() else 'none'}")


def _fail(message: str) -> int:
    typer.echo(message, err=True)
    return 1


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie (exited, not yet reaped) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _wait_gone(pids: list[int], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(_pid_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return False
