"""The runs in a folder: naming a new one, picking one, reading what a run left in its folder (its saved
config, its state), and the settings an operator's session on a run's bus takes.

Errors a user can mend (a bad run name, no run to pick, a secure run without its certificates) raise
:class:`RunError`; the CLI shows them as usage errors.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

from common.config import DEFAULT_ENDPOINT, RunConfig, RunPaths, load_config
from common.runtime import runlock
from common.service import bus_settings
from common.wire import protocol

log = logging.getLogger("common.runtime.runs")


class RunError(ValueError):
    """A run that cannot be named, found or reached as asked; the message says why."""


def fresh_run_name(run_dir: Path) -> str:
    """A new run folder name, timestamped like TensorBoard's run folders (``20261215-013000``)."""
    base = time.strftime("%Y%m%d-%H%M%S")
    name, n = base, 1
    while (run_dir / name).exists():
        n += 1
        name = f"{base}-{n}"
    return name


BUS_SOCKET = ("bus", "router.sock")  # under the run folder; the folder `bus/` is made 0700


def local_endpoint(run_path: Path) -> str:
    """The default router endpoint of a plain (not --secure) run: a Unix socket in the run's 0700 ``bus/``
    folder, which only the run's user can open (no TCP port any local user or host-network container could
    reach). RunError when the run folder's path is too long for a socket."""
    from common.wire import bus

    try:
        return bus.unix_endpoint(Path(run_path).resolve().joinpath(*BUS_SOCKET))
    except ValueError as exc:
        raise RunError(str(exc)) from None


def secure_endpoint(listen: str) -> str:
    """The router endpoint of a secure run: tls/ on the same host and port."""
    return "tls/" + listen.split("/", 1)[1] if listen.startswith("tcp/") else listen


def runs_by_age(run_dir: Path) -> list[Path]:
    """Run folders (those with a saved config), newest first."""
    if not run_dir.is_dir():
        return []
    found = [p for p in run_dir.iterdir() if RunPaths(p).config.exists()]
    return sorted(found, key=lambda p: RunPaths(p).config.stat().st_mtime, reverse=True)


def check_run_name(run: str) -> str:
    """``run``, when it can name a run (its keys live under ``mac/<run>/``); RunError if not."""
    try:
        protocol.Keys(run)
    except ValueError as exc:  # the name's rule, as the keys check it
        raise RunError(f"--run: {exc}") from None
    return run


def pick_run(run: str | None, run_dir: Path, live_only: bool = True) -> str:
    """``run`` checked, or (when None) the newest live run in ``run_dir`` (logged: the user sees which)."""
    if run is not None:
        return check_run_name(run)
    for path in runs_by_age(run_dir):
        if not live_only or not runlock.is_free(path):
            log.info("run %s (the newest%s run in %s)", path.name, " live" if live_only else "", run_dir)
            return path.name
    raise RunError(f"no {'live ' if live_only else ''}run in {run_dir}; name one with --run")


def clear_run_folder(path: Path) -> None:
    """Delete what an older run left in ``path``, except the run's lock file (held by the caller)."""
    for entry in path.iterdir():
        if entry.name == runlock.LOCK_NAME:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def read_state(run_path: Path) -> dict | None:
    """The run's state file as the supervisor last wrote it, or None (no file, or not JSON yet)."""
    try:
        return json.loads(RunPaths(run_path).state.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def live_services(run_path: Path) -> dict[str, int]:
    """name -> pid of the run's live services, each confirmed by holding the run's lock."""
    state = read_state(run_path) or {}
    members = set(runlock.holders(run_path))
    return {name: s["pid"] for name, s in state.get("services", {}).items() if s.get("pid") in members}


def read_config(run_path: Path, overrides: dict | None = None) -> RunConfig:
    """The run's saved config (what `mac up` wrote), with ``overrides`` (dotted keys) over it."""
    return load_config(RunPaths(run_path).config, overrides)


def operator_settings(run_path: Path, certs: Path | None) -> dict:
    """Session settings of the operator identity for a run (TLS files when the run's bus is secure).

    A run started elsewhere (the compose stack, another host) has no folder here: `certs` alone then means
    its bus is secure, with the operator identity in that folder."""
    if RunPaths(run_path).config.exists():
        cfg = read_config(run_path, {"bus.certs": str(certs)} if certs else None)
    elif certs:
        cfg = load_config(None, {"bus.secure": True, "bus.certs": str(certs),
                                 "listen": secure_endpoint(DEFAULT_ENDPOINT)})
    else:
        return {}
    try:
        return bus_settings(cfg, "operator")
    except Exception as exc:  # CertError: a clear message, not a traceback
        raise RunError(f"run {cfg.run!r} has a secure bus: {exc}") from None
