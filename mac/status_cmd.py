"""`mac status`: a live per-service table (or one JSON object) from the services' stats on the bus."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

from common import bus, protocol
from common.config import DEFAULT_ENDPOINT
from mac.supervisor import read_state


class StatsView:
    """Latest stats per (service, id), gathered by a subscriber on the run's stats keys."""

    def __init__(self, session, run: str):
        self.keys = protocol.Keys(run)
        self._lock = threading.Lock()
        self.latest: dict[tuple[str, str], dict] = {}
        self.alive: set[str] = set()
        self._sub = session.declare_subscriber(self.keys.stats_all, self._on_stats)
        for reply in session.liveliness().get(self.keys.alive_all, timeout=2.0):
            if reply.ok is not None:
                try:
                    service, sid = self.keys.service_and_id(str(reply.ok.key_expr))
                except protocol.ProtocolError:
                    continue
                self.alive.add(f"{service}/{sid}")

    def _on_stats(self, sample) -> None:
        try:
            st = protocol.decode_stats(sample.payload.to_bytes())
        except protocol.ProtocolError:
            return
        with self._lock:
            self.latest[(st.service, st.id)] = st.fields

    def complete(self) -> bool:
        with self._lock:
            seen = {f"{s}/{i}" for s, i in self.latest}
        return bool(self.alive) and self.alive <= seen

    def summary(self, run: str) -> dict:
        with self._lock:
            latest = dict(self.latest)
        actors = sorted(((i, f) for (s, i), f in latest.items() if s == "actor"), key=lambda x: int(x[0]))
        out = {
            "run": run,
            "actors": [{"id": i, **f} for i, f in actors],
            "replay": latest.get(("replay", "0"), {}),
            "learner": latest.get(("learner", "0"), {}),
            "supervisor": latest.get(("supervisor", "0"), {}),
            "alive": sorted(self.alive),
        }
        return out


def _table(summary: dict):
    from rich.console import Group
    from rich.table import Table

    def f(x, spec=".1f"):
        return "-" if x is None else (format(x, spec) if isinstance(x, int | float) else str(x))

    actors = Table(title=f"run {summary['run']}: actors")
    for col in ("id", "env steps", "steps/s", "episodes", "mean return", "success", "gap passed", "version"):
        actors.add_column(col, justify="right")
    for a in summary["actors"]:
        actors.add_row(a["id"], f(a.get("env_steps"), ","), f(a.get("steps_per_s")), f(a.get("episodes"), ","),
                       f(a.get("mean_return")), f(a.get("success_rate"), ".0%"), f(a.get("gap_pass_rate"), ".0%"),
                       f(a.get("policy_version"), ","))
    r, lrn = summary["replay"], summary["learner"]
    services = Table(title="replay and learner")
    for col in ("service", "figures"):
        services.add_column(col)
    services.add_row("replay", f"size {f(r.get('size'), ',')}/{f(r.get('capacity'), ',')}  inserts/s "
                     f"{f(r.get('inserts_per_s'), '.0f')}  samples/s {f(r.get('samples_per_s'), '.0f')}  "
                     f"rejected {f(r.get('rejected'), ',')}")
    services.add_row("learner", f"updates {f(lrn.get('updates'), ',')}  updates/s {f(lrn.get('updates_per_s'))}  "
                     f"version {f(lrn.get('policy_version'), ',')}  lag {f(lrn.get('lag_min'), ',')}/"
                     f"{f(lrn.get('lag_mean'))}/{f(lrn.get('lag_max'), ',')}  critic loss "
                     f"{f(lrn.get('losses_critic'), '.3g')}  actor loss {f(lrn.get('losses_actor'), '.3g')}")
    return Group(actors, services)


def status(
    run: Annotated[str, typer.Option(help="Run name.")] = "default",
    connect: Annotated[str | None, typer.Option(help="Router endpoint (default: the run's own).")] = None,
    run_dir: Annotated[Path, typer.Option(help="Folder that holds runs (to find the run's router).")] = Path("runs"),
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
    once: Annotated[bool, typer.Option(help="Print once and exit instead of refreshing every second.")] = False,
    wait: Annotated[float, typer.Option(help="Seconds to gather stats before the first print.")] = 3.0,
) -> None:
    """Per-service figures of a running run: actors, replay, learner."""
    if connect is None:
        state = read_state(run_dir / run)
        connect = state["listen"] if state and state.get("listen") else DEFAULT_ENDPOINT
    with bus.open_session(mode="client", connect=[connect]) as session:
        view = StatsView(session, run)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and not view.complete():
            time.sleep(0.1)
        if once:
            summary = view.summary(run)
            if as_json:
                typer.echo(json.dumps(summary))
            else:
                from rich.console import Console

                Console().print(_table(summary))
            return
        try:
            if as_json:
                while True:
                    typer.echo(json.dumps(view.summary(run)))
                    time.sleep(1.0)
            from rich.live import Live

            with Live(_table(view.summary(run)), refresh_per_second=1) as live:
                while True:
                    time.sleep(1.0)
                    live.update(_table(view.summary(run)))
        except KeyboardInterrupt:
            pass
