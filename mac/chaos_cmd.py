"""`mac chaos`: kill -9 random services of a live run, then check that nothing the run promised broke.

Every ``--every`` seconds one service of the run (an actor, the replay or the learner) gets SIGKILL;
the supervisor restarts it. Meanwhile a session on the run's router watches the weights broadcasts
and every service's stats. At the end (after a settling pause) it reports and checks:

- ``lost`` and ``duplicates`` (transitions) as the replay counts them: lost must be 0;
- whether weights versions only ever went up, on the bus and in every actor process;
- the updates each learner restart lost (last figure of the old learner minus the first of the new);
- orphans: processes holding the run's lock that are not the supervisor or one of its children;
- whether the run reached its ``max_steps`` (when it has one) and did not fail.

With ``--hostile`` a hostile actor joins (common.runtime.hostile): every ``--attack-every`` seconds it makes
one attack (stream numbers at the int64 edge, hundreds of actor ids, stats forged as the replay, a flood,
poisoned rewards, a weights-query burst), and the report also checks that the run kept training (learner
updates and stored rows went up after the first attack), that no forged figure was believed, and what the
replay and learner refused.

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
    targets: Annotated[str, typer.Option(help="Services to kill, comma separated: actor, replay, learner; "
                                              "none: kill nothing (with --hostile).")]
    = "actor,replay,learner",
    hostile: Annotated[bool, typer.Option("--hostile", help="Also attack the run as one hostile actor (items of "
                                          "the hardening issue: stream numbers, actor ids, forged stats, flood, "
                                          "poisoned rewards, weights queries).")] = False,
    attack_every: Annotated[float, typer.Option(help="Seconds between the hostile actor's attacks.",
                                                min=0.5)] = 10.0,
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
    kinds = {t.strip() for t in targets.split(",") if t.strip()} - {"none"}
    if not kinds <= {"actor", "replay", "learner"} or not (kinds or hostile):
        raise typer.BadParameter(f"--targets: expected some of actor, replay, learner (or none with --hostile); "
                                 f"got {targets!r}")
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
        attacker, own_session = _hostile_actor(session, keys, cfg, rng) if hostile else (None, None)
        baseline: dict = {}
        from rich.progress import Progress

        end = time.monotonic() + minutes * 60.0
        with Progress(transient=True, disable=as_json) as progress:
            task = progress.add_task(f"chaos on {run}", total=minutes * 60.0)
            t0 = time.monotonic()
            next_kill = t0 + every if kinds else float("inf")
            next_attack = t0 + min(attack_every, 5.0)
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
                if attacker is not None and time.monotonic() >= next_attack:
                    if not baseline:
                        baseline = _progress_figures(board)
                    kind = rng.choice(attacker.available())
                    try:
                        sent = attacker.attack(kind)
                        log.info("hostile actor: %s (%d messages)", kind, sent)
                    except Exception as exc:  # noqa: BLE001 - a refused put or query must not end chaos
                        log.info("hostile actor: %s refused on the way (%s)", kind, exc)
                    next_attack = time.monotonic() + attack_every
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
        if attacker is not None:
            report = ChaosMonitor.judge_hostile(report, attacker.sent, baseline, _progress_figures(board),
                                                replay, board.get("learner"))
        if own_session is not None:
            own_session.close()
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
        if "hostile" in report:
            h = report["hostile"]
            typer.echo(f"  hostile: {sum(h['attacks'].values())} messages ({h['attacks']}); kept training "
                       f"{h['kept_training']}; forged stats believed {h['forged_stats_believed']}; refused "
                       f"{h['refused']}")
        typer.echo("  OK: every invariant held" if report["ok"] else f"  BROKEN: {'; '.join(report['broken'])}")
    raise typer.Exit(0 if report["ok"] else 1)


def _progress_figures(board: StatsBoard) -> dict:
    """What says the run is training: the learner's updates and the rows the replay stored."""
    return {"updates": int(board.get("learner").get("updates") or 0),
            "inserted": int(board.get("replay").get("total_inserted") or 0)}


def _hostile_actor(session, keys, cfg, rng):
    """The attacker and the session it uses (to be closed): on a plain bus an extra actor id on the operator's
    session; on a locked one the last actor's own identity (a stolen or compromised actor), its own session."""
    import numpy as np

    from common.runtime.hostile import HostileActor
    from common.wire.protocol import reward_bound

    locked = cfg.bus.secure and cfg.bus.access_control
    sid = str(max(cfg.actors - 1, 0))
    own = None
    if locked:
        own = bus.open_session(mode="client", connect=[cfg.listen], **bus_settings(cfg, bus.identity("actor", sid)))
    attacker = HostileActor(own or session, keys, cfg.obs_dim, np.random.default_rng(rng.randrange(1 << 30)),
                            [sid] if locked else ["hostile"], reward_bound(cfg.env, cfg.agent.n_step),
                            pick_ids=not locked)
    return attacker, own
