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

from common.config import (
    DEFAULT_ENDPOINT,
    RUN_DIR,
    ConfigError,
    RunConfig,
    RunPaths,
    load_config,
    save_config,
    to_toml,
)
from common.runtime import runlock
from common.runtime.runs import (
    RunError,
    check_run_name,
    clear_run_folder,
    fresh_run_name,
    local_endpoint,
    operator_settings,
    pick_run,
    read_state,
    secure_endpoint,
)
from common.runtime.supervisor import Supervisor
from common.service import signal_setter
from common.wire import protocol

log = logging.getLogger("mac.run")


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def progress_line(t: dict, max_steps: int) -> str:
    steps = f"{t['env_steps']:,}" + (f"/{max_steps:,}" if max_steps else "")
    held_out = ""
    if t.get("heldout_success") is not None:
        held_out = (f"  held-out {_fmt(t['heldout_success'], '.0%')} (best {_fmt(t.get('best_success'), '.0%')}, "
                    f"{t.get('evaluations', 0)} evals)")
    return (f"steps {steps}  {t['steps_per_s']:.0f} steps/s  updates {t['updates']:,} "
            f"({t['updates_per_s']:.0f}/s)  return {_fmt(t['mean_return'], '.1f')}  "
            f"success {_fmt(t['success_rate'], '.0%')}{held_out}  restarts {t['restarts']}")


def best_policy_hint(config: RunConfig) -> str | None:
    """Where the run's best policy is and the `mac eval` command that tries it on the test block (None: no file)."""
    from common.config import TEST_SEEDS

    paths = config.paths
    best = paths.best if paths.best.exists() else paths.policy if paths.policy.exists() else None
    if best is None:
        return None
    what = "best held-out policy" if best == paths.best else "latest policy (no evaluation yet)"
    return f"{what}: {best}; try it: mac eval --policy {best} --seed {TEST_SEEDS} --episodes 30"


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


def supervise(config: RunConfig, config_file: Path, resume: bool, show_progress: bool,
              lock_fd: int | None = None) -> int:
    """Run the supervisor in this process until max steps, a signal or a crash loop. Returns an exit code
    (3: a service failed)."""
    sup = Supervisor(config, config_file, resume, lock_fd=lock_fd)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal_setter(sup.stop_requested))  # never set an Event inside a handler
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
            if sup.status == "starting" and sup.all_up():
                sup.status = "running"
                sup.write_state()
                log.info("all %d services up after %.1f s", len(sup.children), time.monotonic() - started)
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
            if sup.failed:
                log.error("run %s failed: %s; stopping the run", config.run, sup.failed)
                break
    finally:
        if live is not None:
            live.stop()
            root.handlers = saved_handlers
        sup.stop()
    log.info("run %s %s: %s", config.run, sup.status, progress_line(sup.totals(), config.max_steps))
    hint = best_policy_hint(config)
    if hint:
        log.info("%s", hint)
    return 3 if sup.failed else 0


def _usage(call, *args, **kwargs):
    """``call(*args, **kwargs)``, its RunError shown as a usage error."""
    try:
        return call(*args, **kwargs)
    except RunError as exc:
        raise typer.BadParameter(str(exc)) from None


def up(
    actors: Annotated[int | None, typer.Option(help="Number of actor processes (default 4, or the saved "
                                                    "config's on --resume).", min=0)] = None,
    run: Annotated[str | None, typer.Option(help="Run name: Zenoh keys live under mac/<run>/ (default: a new "
                                                 "timestamped name; with --resume, the newest run).")] = None,
    run_dir: Annotated[Path | None, typer.Option(help=f"Folder that holds runs (default: ./{RUN_DIR}).")] = None,
    morphology: Annotated[str | None, typer.Option(help="squeezable, fixed (X) or fixed-h (H).")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Stop after this many env steps in all (0: never).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of envs, nets and sampling.")] = None,
    listen: Annotated[str | None, typer.Option(help="Router endpoint (default: a Unix socket in the run folder, "
                                                    "runs/<run>/bus/router.sock, only this user can open; with "
                                                    "--secure tls/127.0.0.1:7447), e.g. tcp/127.0.0.1:7447.")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML config file; CLI options override it.")] = None,
    preset: Annotated[str | None, typer.Option(help="Recipe under the config file: paper (Table 1, the paper's "
                                                    "episode rules), mac (the task rules and TD3 "
                                                    "from pixels), pixels (mac with an asymmetric actor-critic and "
                                                    "proprioception: the recipe that learns, make up's) or "
                                                    "mac-state (mac on the privileged state, no camera).")] = None,
    device: Annotated[str | None, typer.Option(help="Learner device: cpu or cuda.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run: checkpoint, replay snapshot, counters.")] = False,
    fresh: Annotated[bool, typer.Option(help="Discard what an older run left in the run folder and start anew.")]
    = False,
    secure: Annotated[bool, typer.Option(help="Mutual TLS on every link and access control at the router (default "
                                              "deny); the router listens on tls/ only.")] = False,
    certs: Annotated[Path | None, typer.Option(help="With --secure: certificates from mac certs (default: made in "
                                                    "the run folder's certs/).")] = None,
    detach: Annotated[bool, typer.Option(help="Return once every service is up (alive, and serving: its first stats "
                                              "out); stop with mac down.")] = False,
    start_timeout: Annotated[float, typer.Option(help="With --detach: seconds for every service to come up; past "
                                                      "them the run is stopped and mac up fails.")] = 180.0,
) -> None:
    """Start a training run: a Zenoh router, the replay, the learner and N actors, supervised."""
    if resume and fresh:
        raise typer.BadParameter("--resume and --fresh exclude each other")
    if not start_timeout > 0:
        raise typer.BadParameter(f"{start_timeout} is not a positive number of seconds", param_hint="'--start-timeout'")
    if run is not None:
        _usage(check_run_name, run)
    overrides = {"actors": actors, "run": run, "run_dir": str(run_dir) if run_dir else None,
                 "env.morphology": morphology, "max_steps": max_steps, "seed": seed, "listen": listen,
                 "learner.device": device, "bus.secure": True if secure else None,
                 "bus.certs": str(certs) if certs else None}
    if secure:  # the router's endpoint: tls/ on the host and port the options or the config file give
        plain = {**overrides, "bus.secure": None}
        overrides["listen"] = secure_endpoint(listen or resolve_config(config, resume, plain, preset).listen)
    cfg = resolve_config(config, resume, overrides, preset)
    if run is None and cfg.run == RunConfig.run:  # neither --run nor the config file named the run
        name = _usage(pick_run, None, Path(cfg.run_dir), live_only=False) if resume \
            else fresh_run_name(Path(cfg.run_dir))
        cfg = resolve_config(config, resume, {**overrides, "run": name}, preset)
    if listen is None and not cfg.bus.secure and cfg.listen == DEFAULT_ENDPOINT:
        # No endpoint asked for: a Unix socket in the run folder (0700), not a TCP port every local user reaches.
        cfg = resolve_config(config, resume, {**overrides, "run": cfg.run,
                                              "listen": _usage(local_endpoint, cfg.path)}, preset)
    try:
        lock_fd = runlock.acquire(cfg.path)  # before anything is written: a second `mac up` changes nothing
    except runlock.RunBusy as exc:
        raise typer.BadParameter(f"run {cfg.run!r} is already up: {exc}") from None
    try:
        older = cfg.paths.config.exists() or cfg.paths.state.exists()
        if older and not (resume or fresh):
            raise typer.BadParameter(f"run folder {cfg.path} holds an older run; add --resume to continue it, "
                                     "--fresh to discard it, or pick another --run")
        if fresh:
            clear_run_folder(cfg.path)
        if cfg.bus.secure:  # a CA and a certificate per identity (valid ones are kept)
            from common.wire.certs import CertError, make_certs

            host = cfg.listen.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
            extra = () if host in ("127.0.0.1", "localhost") else (host,)
            try:
                made = make_certs(cfg.cert_dir, cfg.actors, run=cfg.run, hosts=extra)
            except (CertError, ValueError) as exc:  # e.g. an actor id that was revoked
                raise typer.BadParameter(f"certificates in {cfg.cert_dir}: {exc}") from None
            log.info("certificates for %d identities in %s", len(made), cfg.cert_dir)
        saved = save_config(cfg, cfg.path)  # whole or not at all: --resume must never meet half a config
        if not detach:
            raise typer.Exit(supervise(cfg, saved, resume, show_progress=sys.stderr.isatty(), lock_fd=lock_fd))
        cmd = [sys.executable, "-m", "mac.cli", "supervise", "--config-file", str(saved)]
        if resume:
            cmd.append("--resume")
        env = {**os.environ, runlock.FD_ENV: str(lock_fd)}
        with open(cfg.paths.supervisor_log, "ab") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, pass_fds=(lock_fd,), env=env)
    finally:
        os.close(lock_fd)  # the supervisor (and through it every service) holds the lock from here on
    deadline = time.monotonic() + start_timeout
    try:
        while time.monotonic() < deadline:
            state = read_state(cfg.path)
            if proc.poll() is not None:
                raise typer.Exit(_fail(f"the supervisor exited with {proc.returncode}; see {cfg.paths.supervisor_log}"))
            if state and state.get("supervisor_pid") == proc.pid and state.get("status") == "running":
                typer.echo(f"run {cfg.run} is up: {len(state['services'])} services, router {cfg.listen}, supervisor "
                           f"pid {proc.pid}; watch: mac status --run {cfg.run}; stop: mac down --run {cfg.run}")
                return
            time.sleep(0.2)
    except KeyboardInterrupt:
        _stop_started(proc, cfg)
        raise typer.Exit(_fail(f"interrupted; stopped the run {cfg.run}")) from None
    freed = _stop_started(proc, cfg)
    raise typer.Exit(_fail(f"services did not all come up within {start_timeout:g} s (--start-timeout); stopped the "
                           f"run {cfg.run}" + ("" if freed else f" (its lock {runlock.lock_path(cfg.path)} is still "
                                                                "held)") + f"; see the logs in {cfg.paths.logs}"))


def _stop_started(proc: subprocess.Popen, cfg: RunConfig) -> bool:
    """Stop the run a `mac up --detach` started (its supervisor stops the services in order), and wait until
    none of its processes holds the run lock; what is still there after the supervisor's stop timeouts is killed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 3 * cfg.supervisor.stop_timeout_s + 10.0  # actors, learner, replay in turn
    while not runlock.is_free(cfg.path) and time.monotonic() < deadline:
        time.sleep(0.2)
    for pid in runlock.holders(cfg.path):
        log.error("process %d of run %s did not stop; killing it", pid, cfg.run)
        _signal(pid, signal.SIGKILL)
    deadline = time.monotonic() + 10.0
    while not runlock.is_free(cfg.path) and time.monotonic() < deadline:
        time.sleep(0.1)
    try:
        proc.wait(10.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return runlock.is_free(cfg.path)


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
    lock_fd = runlock.inherited_fd()
    if lock_fd is None:
        try:
            lock_fd = runlock.acquire(cfg.path)
        except runlock.RunBusy as exc:
            raise typer.BadParameter(str(exc)) from None
    raise typer.Exit(supervise(cfg, config_file, resume, show_progress=False, lock_fd=lock_fd))


def down(
    run: Annotated[str | None, typer.Option(help="Run name (default: the newest live run).")] = None,
    run_dir: Annotated[Path, typer.Option(help="Folder that holds runs.")] = Path(RUN_DIR),
    timeout: Annotated[float, typer.Option(help="Seconds to wait for a graceful stop before killing.")] = 120.0,
    over_bus: Annotated[bool, typer.Option("--bus", help="Send shutdown over the bus (as the operator identity on "
                                                         "a secure bus): for runs whose processes are elsewhere.")]
    = False,
    connect: Annotated[str | None, typer.Option(help="With --bus: the router endpoint (default: the run's own).")]
    = None,
    certs: Annotated[Path | None, typer.Option(help="With --bus: a secure run's certificates (default: the run's "
                                                    "own).")] = None,
) -> None:
    """Stop a run gracefully: final checkpoint and snapshot written, no process of the run left behind.

    The run's processes are those holding its lock file open: a pid in state.json that now belongs
    to another program is never signalled. Returns once none of the run's processes is left.
    With --bus, a shutdown goes over the bus instead (every service and the supervisor stop).
    """
    run = _usage(pick_run, run, run_dir, live_only=not over_bus)
    path = run_dir / run
    if over_bus:
        _down_over_bus(run, path, connect, certs, timeout)
        return
    if not path.is_dir():
        raise typer.BadParameter(f"no run folder at {path}; is {run!r} a run started with mac up?")
    state = read_state(path) or {}
    members = runlock.holders(path)
    if not members:
        typer.echo(f"run {run} is not up (no process holds {runlock.lock_path(path)})")
        return
    sup_pid = state.get("supervisor_pid")
    first = [sup_pid] if sup_pid in members else members  # the supervisor stops its children in order
    signalled = set(first)
    for pid in first:
        _signal(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while not runlock.is_free(path) and time.monotonic() < deadline:
        left = set(runlock.holders(path))
        if sup_pid not in left:  # the supervisor is gone: stop what it left, each process once
            for pid in left - signalled:
                _signal(pid, signal.SIGTERM)
            signalled |= left
        time.sleep(0.2)
    left = runlock.holders(path)
    if left:
        log.error("processes %s of run %s did not stop in %.0f s; killing them", left, run, timeout)
        for pid in left:
            _signal(pid, signal.SIGKILL)
        while not runlock.is_free(path):
            time.sleep(0.1)
    ckpt = RunPaths(path).checkpoint
    typer.echo(f"run {run} is down; checkpoint: {ckpt if ckpt.exists() else 'none'}")


def _down_over_bus(run: str, path: Path, connect: str | None, certs: Path | None, timeout: float) -> None:
    from common.wire import bus

    state = read_state(path) or {}
    endpoint = connect or state.get("listen")
    if not endpoint:
        raise typer.BadParameter(f"no router endpoint for run {run!r}: give --connect")
    keys = protocol.Keys(run)
    with bus.open_session(mode="client", connect=[endpoint], **_usage(operator_settings, path, certs)) as session:
        pub = session.declare_publisher(keys.control)
        try:
            bus.wait_matched(pub, keys.control, 10.0)
        except TimeoutError:
            raise typer.BadParameter(f"no service of run {run!r} listens at {endpoint}") from None
        pub.put(protocol.encode_control("shutdown"))
        deadline = time.monotonic() + timeout
        alive = session.liveliness()
        while time.monotonic() < deadline:  # until no service of the run is left on the bus
            if not list(alive.get(keys.alive_all, timeout=1.0)):
                break
            time.sleep(0.5)
        else:
            raise typer.Exit(_fail(f"services of run {run} still alive after {timeout:.0f} s"))
    if path.is_dir():
        deadline = time.monotonic() + timeout
        while not runlock.is_free(path) and time.monotonic() < deadline:
            time.sleep(0.2)
    typer.echo(f"run {run} is down (shutdown sent over the bus to {endpoint})")


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _fail(message: str) -> int:
    typer.echo(message, err=True)
    return 1
