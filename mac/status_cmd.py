"""`mac status`: a live per-service table (or one JSON object) from the services' stats on the bus."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Annotated

import typer

from common.config import DEFAULT_ENDPOINT, RUN_DIR
from common.runtime.runs import RunError, operator_settings, pick_run, read_state
from common.stats import StatsBoard
from common.wire import bus


def summarize(board: StatsBoard, run: str) -> dict:
    """One JSON-able object: actors (sorted by id), replay, learner, supervisor, alive services."""
    latest = board.latest()
    actors = sorted(((i, f) for (s, i), f in latest.items() if s == "actor"), key=lambda x: (len(x[0]), x[0]))
    return {
        "run": run,
        "actors": [{"id": i, **f} for i, f in actors],
        "replay": latest.get(("replay", "0"), {}),
        "learner": latest.get(("learner", "0"), {}),
        "evaluator": latest.get(("evaluator", "0"), {}),
        "supervisor": latest.get(("supervisor", "0"), {}),
        "alive": sorted(board.alive()),
    }


def _complete(board: StatsBoard) -> bool:
    seen = {f"{s}/{i}" for s, i in board.latest()}
    alive = board.alive()
    return bool(alive) and alive <= seen


def _table(summary: dict):
    from rich.console import Group
    from rich.table import Table

    def f(x, spec=".1f"):
        return "-" if x is None else (format(x, spec) if isinstance(x, int | float) else str(x))

    actors = Table(title=f"run {summary['run']}: actors")
    # demonstrations (agent.demo_episodes): a column only in runs that fly them
    demos = any(isinstance(a.get("demo_steps"), int) and a["demo_steps"] > 0 for a in summary["actors"])
    for col in ("id", "env steps", "steps/s", "episodes", "mean return", "success", "gap passed", "version",
                *(("demos",) if demos else ())):
        actors.add_column(col, justify="right")
    for a in summary["actors"]:
        demo = (f"{f(a.get('demo_episodes'), ',')} ({f(a.get('demo_steps'), ',')} steps, "
                f"{f(a.get('demo_success_rate'), '.0%')} success)",) if demos else ()
        actors.add_row(a["id"], f(a.get("env_steps"), ","), f(a.get("steps_per_s")), f(a.get("episodes"), ","),
                       f(a.get("mean_return")), f(a.get("success_rate"), ".0%"), f(a.get("gap_pass_rate"), ".0%"),
                       f(a.get("policy_version"), ","), *demo)
    r, lrn = summary["replay"], summary["learner"]
    services = Table(title="replay, learner and evaluator")
    for col in ("service", "figures"):
        services.add_column(col)
    services.add_row("replay", f"size {f(r.get('size'), ',')}/{f(r.get('capacity'), ',')}  inserts/s "
                     f"{f(r.get('inserts_per_s'), '.0f')}  samples/s {f(r.get('samples_per_s'), '.0f')}  "
                     f"rejected {f(r.get('rejected'), ',')}  lost {f(r.get('lost'), ',')}  duplicates "
                     f"{f(r.get('duplicates'), ',')}  not durable {f(r.get('not_durable'), ',')}  "
                     f"persist errors {f(r.get('persist_errors'), ',')}")
    services.add_row("learner", f"updates {f(lrn.get('updates'), ',')}  updates/s {f(lrn.get('updates_per_s'))}  "
                     f"version {f(lrn.get('policy_version'), ',')}  lag {f(lrn.get('lag_min'), ',')}/"
                     f"{f(lrn.get('lag_mean'))}/{f(lrn.get('lag_max'), ',')}  critic loss "
                     f"{f(lrn.get('losses_critic'), '.3g')}  actor loss {f(lrn.get('losses_actor'), '.3g')}")
    ev = summary.get("evaluator") or {}
    if ev:
        hits = {k[len("eval_hit_"):]: v for k, v in ev.items() if k.startswith("eval_hit_") and v}
        services.add_row("evaluator", f"held-out success {f(ev.get('eval_success_rate'), '.0%')} at "
                         f"{f(ev.get('eval_env_steps'), ',')} env steps (version {f(ev.get('eval_version'), ',')})  "
                         f"best {f(ev.get('best_success_rate'), '.0%')} (version {f(ev.get('best_version'), ',')})  "
                         f"gap passes {f(ev.get('eval_gap_pass_rate'), '.0%')}  collisions {hits or '-'}  "
                         f"evaluations {f(ev.get('evaluations'), ',')}  cpu {f(ev.get('cpu_share'), '.0%')}")
    return Group(actors, services)


def status(
    run: Annotated[str | None, typer.Option(help="Run name (default: the newest live run).")] = None,
    connect: Annotated[str | None, typer.Option(help="Router endpoint (default: the run's own).")] = None,
    run_dir: Annotated[Path, typer.Option(help="Folder that holds runs (to find the run's router).")] = Path(RUN_DIR),
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    once: Annotated[bool, typer.Option(help="Print once and exit instead of refreshing every second.")] = False,
    wait: Annotated[float, typer.Option(help="Seconds to gather stats before the first print.")] = 3.0,
    certs: Annotated[Path | None, typer.Option(help="A secure run's certificates (default: the run's own); "
                                                    "status connects as the operator identity.")] = None,
    experiment: Annotated[Path | None, typer.Option(help="An experiment's folder (mac experiment's --out, e.g. "
                                                         "results/main): each run's phase and held-out figures, "
                                                         "from its files; no bus.")] = None,
) -> None:
    """Per-service figures of a running run (actors, replay, learner), or the runs of an experiment."""
    if experiment is not None:
        _experiment_status(experiment, as_json, once)
        return
    try:
        run = pick_run(run, run_dir)
    except RunError as exc:
        raise typer.BadParameter(str(exc)) from None
    if connect is None:
        state = read_state(run_dir / run)
        connect = state["listen"] if state and state.get("listen") else DEFAULT_ENDPOINT
    logging.getLogger("common.wire.bus").setLevel(logging.WARNING)  # keep the table (or the JSON) alone
    try:
        settings = operator_settings(run_dir / run, certs)
        session = bus.open_session(mode="client", connect=[connect], **settings)
    except Exception as exc:  # zenoh raises its own error type when nothing listens there
        state = read_state(run_dir / run)
        hint = f" (its state file says: {state['status']})" if state else ""
        why = str(exc).split(" at /")[0].rstrip(". ")
        typer.echo(f"cannot reach run {run!r} at {connect}: {why}. Is it up{hint}? Start it with mac up.", err=True)
        raise typer.Exit(1) from None
    with session:
        board = StatsBoard(session, run)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and not _complete(board):
            time.sleep(0.1)
        if once:
            summary = summarize(board, run)
            if as_json:
                typer.echo(json.dumps(summary))
            else:
                from rich.console import Console

                Console().print(_table(summary))
            return
        try:
            if as_json:
                while True:
                    typer.echo(json.dumps(summarize(board, run)))
                    time.sleep(1.0)
            from rich.live import Live

            with Live(_table(summarize(board, run)), refresh_per_second=1) as live:
                while True:
                    time.sleep(1.0)
                    live.update(_table(summarize(board, run)))
        except KeyboardInterrupt:
            pass


def _experiment_table(rows: list[dict], title: str):
    from rich.table import Table

    t = Table(title=title)
    for col in ("run", "state", "phase", "progress", "held-out success", "age / wall"):
        t.add_column(col, justify="left" if col in ("run", "state", "phase") else "right")
    for r in rows:
        run = f"{r['body']} s{r['seed']}"
        if r["state"] == "done":
            t.add_row(run, "done", "", "", f"teacher {r['teacher_success']:.2f}, student {r['student_success']:.2f}",
                      f"{r['wall_min']:.1f} min")
        elif r["state"] in ("running", "interrupted"):
            of = r.get("of") or 0
            done = f"{r.get('steps', 0):,}/{of:,}" if of else ""
            held = "-" if r.get("heldout_success") is None else f"{r['heldout_success']:.2f} at {r['heldout_at']}"
            t.add_row(run, r["state"], r.get("phase", "?"), done, held, f"{r['age_s']:.0f} s ago")
        else:
            t.add_row(run, r["state"], "", "", "", "")
    return t


def _experiment_status(folder: Path, as_json: bool, once: bool) -> None:
    from common.local.experiment.status import experiment_status

    def rows() -> list[dict]:
        try:
            return experiment_status(folder)
        except (OSError, ValueError, KeyError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--experiment") from None

    if as_json:
        typer.echo(json.dumps(rows()))
        return
    from rich.console import Console
    from rich.live import Live

    if once:
        Console().print(_experiment_table(rows(), f"experiment {folder}"))
        return
    try:
        with Live(_experiment_table(rows(), f"experiment {folder}"), refresh_per_second=1) as live:
            while True:
                time.sleep(2.0)
                live.update(_experiment_table(rows(), f"experiment {folder}"))
    except KeyboardInterrupt:
        pass
