"""`mac chaos`: kill -9 random services of a live run, then check that nothing the run promised broke.

Every ``--every`` seconds one service of the run (an actor, the replay or the learner) gets SIGKILL;
the supervisor restarts it. Meanwhile a session on the run's router watches the weights broadcasts
and every service's stats. At the end (after a settling pause) it reports and checks:

- ``lost`` and ``duplicates`` (transitions) as the replay counts them: lost must be 0;
- whether weights versions only ever went up, on the bus and in every actor process;
- the updates each learner restart lost (last figure of the old learner minus the first of the new);
- orphans: processes holding the run's lock that are not the supervisor or one of its children;
- whether the run reached its ``max_steps`` (when it has one) and did not fail.

Exit code 0 when every invariant held, 1 when one broke (the report says which).
"""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import time
from pathlib import Path
from typing import Annotated

import typer

from common.config import RUN_DIR
from common.runtime import runlock
from common.runtime.chaos import ChaosMonitor
from common.runtime.runs import RunError, live_services, pick_run, read_config, read_state
from common.service import bus_settings
from common.stats import StatsBoard, decode_keyed
from common.wire import bus, protocol

log = logging.getLogger("mac.chaos")


def chaos(
    run: Annotated[str | None, typer.Option(help="Run name (default: the newest live run).")] = None,
    run_dir: Annotated[Path, typer.Option(help="Folder that holds runs.")] = Path(RUN_DIR),
    minutes: Annotated[float, typer.Option(help="How long to keep killing.", min=0.0)] = 10.0,
    every: Annotated[float, typer.Option(help="Seconds between kills.", min=1.0)] = 30.0,
    seed: Annotated[int, typer.Option(help="Seed of the choice of victims.")] = 0,
    targets: Annotated[str, typer.Option(help="Services to kill, comma separated: actor, replay, learner.")]
    = "actor,replay,learner",
    settle: Annotated[float, typer.Option(help="Seconds to let the run recover after the last kill (a run with "
                                               "max_steps is awaited to its end instead).")] = 20.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """SIGKILL random services of a live run every few seconds, then check no invariant broke."""
    try:
        run = pick_run(run, run_dir)
    except RunError as exc:
        raise typer.BadParameter(str(exc)) from None
    path = run_dir / run
    cfg = read_config(path)
    kinds = {t.strip() for t in targets.split(",") if t.strip()}
    if not kinds or not kinds <= {"actor", "replay", "learner"}:
        raise typer.BadParameter(f"--targets: expected some of actor, replay, learner; got {targets!r}")
    if not live_services(path):
        raise typer.BadParameter(f"run {run!r} is not up (no process holds {runlock.lock_path(path)})")
    rng = random.Random(seed)
    monitor = ChaosMonitor()
    keys = protocol.Keys(run)
    logging.getLogger("common.wire.bus").setLevel(logging.WARNING)
    with bus.open_session(mode="client", connect=[cfg.listen], **bus_settings(cfg, "operator")) as session:
        def on_weights(sample) -> None:
            try:
                version, _ = protocol.decode_weights(sample.payload.to_bytes())
            except protocol.ProtocolError:
                return
            monitor.on_weights(version)

        def on_stats(sample) -> None:
            try:
                st = decode_keyed(keys, sample.key_expr, sample.payload.to_bytes())
            except (protocol.ProtocolError, ValueError):  # a bad key or a payload that is not its sender's
                return
            monitor.on_stats(st.service, st.id, st.fields)

        session.declare_subscriber(keys.weights, on_weights)
        session.declare_subscriber(keys.stats_all, on_stats)
        board = StatsBoard(session, run)
        from rich.progress import Progress

        end = time.monotonic() + minutes * 60.0
        with Progress(transient=True, disable=as_json) as progress:
            task = progress.add_task(f"chaos on {run}", total=minutes * 60.0)
            t0 = time.monotonic()
            next_kill = t0 + every
            while time.monotonic() < end:
                state = read_state(path) or {}
                if state.get("status") in ("stopped", "failed"):
                    log.info("the run is %s; chaos ends", state.get("status"))
                    break
                if time.monotonic() >= next_kill:
                    live = {n: p for n, p in live_services(path).items() if n.split("/")[0] in kinds}
                    if live:
                        name = rng.choice(sorted(live))
                        try:
                            os.kill(live[name], signal.SIGKILL)
                            monitor.on_kill(name, live[name])
                            log.info("killed %s (pid %d)", name, live[name])
                        except ProcessLookupError:
                            pass
                    next_kill += every
                progress.update(task, completed=time.monotonic() - t0)
                time.sleep(0.2)
        # Let the restarted services come back and the actors resend (or, for a run with max_steps,
        # let it finish), then judge.
        deadline = time.monotonic() + settle
        if cfg.max_steps:
            deadline = time.monotonic() + max(settle, 900.0)
            while time.monotonic() < deadline and (read_state(path) or {}).get("status") not in ("stopped", "failed"):
                time.sleep(0.5)
            time.sleep(1.0)  # the replay's last stats
        while time.monotonic() < deadline and not cfg.max_steps:
            r = board.get("replay")
            if r.get("missing") == 0 and r.get("not_durable", 1) < 10 * cfg.actor.publish_batch * max(cfg.actors, 1) \
                    and len(live_services(path)) == len(read_state(path).get("services", {})):
                break
            time.sleep(0.5)
        replay = board.get("replay")
        state = read_state(path) or {}
        expected = set(live_services(path).values()) | {state.get("supervisor_pid")}
        orphans = sorted(set(runlock.holders(path)) - expected)
        env_steps = int(replay.get("total_inserted", 0))
        report = monitor.report(replay, orphans, cfg.max_steps, env_steps, state.get("status", "?"))
        board.close()
    if as_json:
        typer.echo(json.dumps(report))
    else:
        lr = report["learner_restarts"]
        typer.echo(f"chaos on {run}: {report['kills']} kills ({', '.join(report['killed']) or 'none'})")
        typer.echo(f"  lost {report['lost']}  duplicates {report['duplicates']}  versions monotonic "
                   f"{report['versions_monotonic']}  orphans {len(orphans)}  learner restarts {len(lr)} "
                   f"(updates lost {[x['updates_lost'] for x in lr]})  env steps {env_steps:,}"
                   + (f"/{cfg.max_steps:,}" if cfg.max_steps else ""))
        typer.echo("  OK: every invariant held" if report["ok"] else f"  BROKEN: {'; '.join(report['broken'])}")
    raise typer.Exit(0 if report["ok"] else 1)
