"""How many actors one replay (durable log on), one router and one learner carry (`mac bench --capacity`).

    from benchmarks.capacity import FULL, run_capacity
    results = run_capacity(load_config(None), FULL, steps_per_s=100.0)
    results["capacity_actors_transitions"], results["capacity_actors_weights"], results["bottleneck_at_1024"]

The replay and the learner run as real service processes behind a router in this process (`ServiceRun`, as
`benchmarks.figures` has them); synthetic actors (`benchmarks.synthetic_actors`: own session each, numbered
transition batches of the config's obs_dim and publish_batch at a real actor's env rate, the replay's flow
honoured, the learner's weights received) run in one or two worker processes. The learner's limiter is open
(it samples as fast as it can, as a learner on an accelerator would), so back-pressure comes from the bus and
the replay, not from this machine's slow learner. On one small host that learner takes a core the services
measured and the load generator need; `learner_nice` (`mac bench --capacity --learner-nice N`) lowers its CPU
priority (every thread and its session group: `common.runtime.priority`), so that it takes what the others
leave (on a real cluster it has a host of its own).
1. transitions: 1, 2, 4, ... actors, one window each, until the replay accepts less than ACCEPT_MIN of the
   rows offered (actors x steps_per_s) or the actors' put latency p99 exceeds P99_MAX_S; per step: rows/s
   offered, published and accepted, put latency, the CPU of the replay, the router, the learner and the
   synthetic actors (core-seconds a second, from /proc), the learner's wait per update, a sample round trip
   measured from the router's session, weights arrivals.
2. weights: 1, 2, 4, ... weights-only subscribers until fewer than ARRIVE_MIN of the broadcasts reach them
   within one broadcast period (counted from the first subscriber that got it); bytes/s through the router.
3. a linear model fitted to the steps and projected to 64, 256 and 1024 actors (`benchmarks.capacity_model`).
The router's CPU is this process's: the router session plus the stats board and the sample probe (both light).
Each ladder stops at its criterion, at its end, or when its time budget would be exceeded; `*_reached` says
whether a criterion stopped it (False: the capacity is a lower bound).
"""

from __future__ import annotations

import logging
import os
import shutil
import statistics
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from benchmarks.capacity_model import capacity_estimate, fit_model, project
from benchmarks.figures import ServiceRun, cpu_by_name
from benchmarks.synthetic_actors import ActorPool, synthetic_rows
from common.config import RunConfig
from common.runtime.priority import check_nice, lower_priority
from common.stats import number
from common.wire import bus, protocol

log = logging.getLogger("benchmarks.capacity")

ACCEPT_MIN = 0.95  # accepted / offered rows below this: the transitions limit
P99_MAX_S = 1.0  # put latency p99 above this: the transitions limit
ARRIVE_MIN = 0.95  # share of (broadcast, subscriber) pairs arriving within one broadcast period
PROJECT_TO = (64, 256, 1024)
REPLAY_COUNTERS = ("rejected", "rejected_quota", "rejected_rate", "rejected_bounds", "out_of_order", "duplicates",
                   "lost")


@dataclass(frozen=True)
class CapacityBudget:
    name: str
    window_s: float  # measured window of each step
    warmup_s: float  # driven before each window (new sessions settle, flow marks start)
    phase_budget_s: float  # a ladder takes no step that would end past this much time
    transitions_ladder: tuple[int, ...]
    weights_ladder: tuple[int, ...]
    processes: int = 2  # worker processes of synthetic actors
    replay_capacity: int = 200_000

    def __post_init__(self) -> None:
        for name in ("transitions_ladder", "weights_ladder"):
            ladder = getattr(self, name)
            if not ladder or list(ladder) != sorted(set(ladder)) or ladder[0] < 1:
                raise ValueError(f"{name}: expected increasing actor counts >= 1, got {ladder}")
        if self.window_s <= 0 or self.processes < 1:
            raise ValueError(f"window_s > 0 and processes >= 1 expected, got {self.window_s}, {self.processes}")


_LADDER = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
FULL = CapacityBudget("full", 10.0, 2.0, 900.0, _LADDER, _LADDER)
QUICK = CapacityBudget("quick", 4.0, 1.0, 180.0, _LADDER, _LADDER)
TINY = CapacityBudget("tiny", 1.5, 0.5, 14.0, (1, 2), (1, 2), processes=1, replay_capacity=20_000)  # its test


# --------------------------------------------------------------------------------------------- measuring
def _percentile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, round(q * (len(xs) - 1))))]


class SampleProbe:
    """Sample round trips (64 rows, one at a time, at most `per_s` a second) from the router's session."""

    def __init__(self, session, run: str, per_s: float = 10.0):
        self.session, self.key, self.per_s = session, protocol.Keys(run).replay_sample, per_s
        self.latencies: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="sample-probe")

    def _loop(self) -> None:
        i = 0
        while not self._stop.is_set():
            i += 1
            t0 = time.perf_counter()
            ok = False
            for reply in self.session.get(self.key, payload=protocol.encode_sample_request(64, i), timeout=2.0):
                ok = reply.ok is not None
            if ok:
                self.latencies.append(time.perf_counter() - t0)
            self._stop.wait(max(0.0, 1.0 / self.per_s - (time.perf_counter() - t0)))

    def __enter__(self) -> SampleProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)


def _arrivals_per_s(arrivals: dict[str, list[tuple[int, float]]], t0: float, t1: float) -> float:
    """Weights messages received a second in [t0, t1], over every subscriber (or pulling actor)."""
    return sum(1 for g in arrivals.values() for _, t in g if t0 <= t <= t1) / max(1e-9, t1 - t0)


def weights_arrivals(arrivals: dict[str, list[tuple[int, float]]], t0: float, t1: float) -> dict:
    """Of the broadcasts first seen in [t0, t1 - period], the share of (broadcast, subscriber) pairs that arrived
    within one broadcast period of the first subscriber to get it (the period: the median gap between
    broadcasts). Arrivals are (version, wall time) per subscriber."""
    first: dict[int, float] = {}
    for got in arrivals.values():
        for v, t in got:
            first[v] = min(t, first.get(v, t))
    times = sorted(first.values())
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    period = statistics.median(gaps) if gaps else None
    out = {"mode": "push", "subscribers": len(arrivals), "broadcasts_seen": len(first), "period_s": period,
           "arrived_share": None, "broadcasts_counted": 0, "arrivals_per_s": _arrivals_per_s(arrivals, t0, t1)}
    if period is None or not arrivals:
        return out
    counted = [v for v, t in first.items() if t0 <= t <= t1 - period]
    if not counted:
        return out
    when = {aid: dict(got) for aid, got in arrivals.items()}
    hits = sum(1 for v in counted for w in when.values() if v in w and w[v] - first[v] <= period)
    out.update(arrived_share=hits / (len(counted) * len(arrivals)), broadcasts_counted=len(counted),
               broadcasts_per_s=1.0 / period if period > 0 else None)
    return out


def pull_answers(asks: dict[str, list[list]], arrivals: dict[str, list[tuple[int, float]]], t0: float, t1: float,
                 period: float) -> dict:
    """Pulling actors (`actor.weights_pull`): of the asks made in [t0, t1 - period], the share answered within
    one pull period; arrivals (replies) a second. Asks are [asked at, answered at or None] per actor."""
    counted = [(a, b) for got in asks.values() for a, b in got if t0 <= a <= t1 - period]
    hits = sum(1 for a, b in counted if b is not None and b - a <= period)
    return {"mode": "pull", "subscribers": len(asks),
            "broadcasts_seen": len({v for got in arrivals.values() for v, _ in got}), "period_s": period,
            "arrived_share": hits / len(counted) if counted else None, "broadcasts_counted": len(counted),
            "arrivals_per_s": _arrivals_per_s(arrivals, t0, t1), "broadcasts_per_s": 1.0 / period}


class Stalled(RuntimeError):
    """The replay and the learner sent no fresh stats for a step's window: the host was swamped past capacity."""


class CapacityRun:
    """One replay + one learner behind this process's router, and a pool of synthetic actors."""

    def __init__(self, config: RunConfig, budget: CapacityBudget, tmp: Path, steps_per_s: float, honour_flow: bool,
                 learner_nice: int = 0):
        self.config, self.budget, self.steps_per_s, self.honour_flow = config, budget, steps_per_s, honour_flow
        self.learner_nice = learner_nice
        self.learner_nice_read: dict = {"threads": [], "autogroup": None}  # read back after lowering it
        self.service = ServiceRun(config, [("replay", "0"), ("learner", "0")], tmp, "capacity",
                                  replay={"snapshot_interval_s": 0.0, "log": True},
                                  agent={"error_buffer": 1e12, "min_size_to_sample": 1000,
                                         "capacity": budget.replay_capacity},
                                  learner={"checkpoint_interval_s": 0.0})
        self.pool: ActorPool | None = None

    def __enter__(self) -> CapacityRun:
        run = self.service.__enter__()
        try:
            self._fill(2048)
            run.wait(lambda: number(run.stats("learner"), "policy_version") > 0, 120)
            cfg = run.config
            self.pull_s = cfg.actor.weights_period_s if cfg.actor.weights_pull else 0.0
            self.pool = ActorPool(cfg.listen, cfg.run, cfg.obs_dim, cfg.state_dim, cfg.actor.publish_batch,
                                  cfg.actor.resend_buffer, self.budget.processes, pull_s=self.pull_s)
            child = {c.service: c.pid for c in run.sup.children}
            if self.learner_nice:
                self.learner_nice_read = lower_priority(child["learner"], self.learner_nice)
            self.pids = {"replay": [child["replay"]], "learner": [child["learner"]], "router": [os.getpid()],
                         "synthetic_actors": self.pool.pids}
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.stop()
        self.service.__exit__(*exc)

    def _fill(self, rows: int) -> None:
        """Enough rows for the learner to start (one unnumbered tool publisher, as benchmarks fill a replay)."""
        run = self.service
        keys = protocol.Keys(run.config.run)
        batch = synthetic_rows(256, run.config.obs_dim, run.config.state_dim)
        with bus.open_session(mode="client", connect=[run.config.listen]) as s:
            pub = s.declare_publisher(keys.transitions("fill"), congestion_control=zenoh.CongestionControl.BLOCK)
            bus.wait_matched(pub, keys.transitions("fill"))
            payload = protocol.encode_transitions("fill", batch)
            for _ in range(-(-rows // 256)):
                pub.put(payload)
            run.wait(lambda: number(run.stats("replay"), "total_inserted") >= rows, 60)

    def settle(self, timeout_s: float = 300.0) -> float | None:
        """Wait until the learner updates again (fresh stats, 20 more updates): a step past capacity leaves the
        replay resends to take in and the learner starved (at 1 024 synthetic actors: 1.0-1.6 million rows resent, no
        update for the whole window), and the next ladder must start from a system that serves. Returns the
        seconds it took, or None when it did not settle in `timeout_s` (logged; the next ladder measures it so)."""
        svc, t0 = self.service, time.monotonic()
        try:
            svc.wait(lambda: number(svc.stats("learner"), "time") > time.time() - 5, timeout_s)
            before = number(svc.stats("learner"), "updates")
            svc.wait(lambda: number(svc.stats("learner"), "updates") >= before + 20,
                     max(1.0, timeout_s - (time.monotonic() - t0)))
        except RuntimeError:
            log.warning("capacity: the learner did not update again within %.0f s", timeout_s)
            return None
        return time.monotonic() - t0

    def _point(self) -> dict:
        """Counters of the replay and the learner as their latest stats carry them, and CPU seconds now."""
        rp, ln = self.service.stats("replay"), self.service.stats("learner")
        return {"inserted": number(rp, "total_inserted"), "replay_time": number(rp, "time"),
                **{k: number(rp, k) for k in REPLAY_COUNTERS},
                "log_bytes": number(rp, "log_bytes"), "updates": number(ln, "updates"),
                "wait_s": number(ln, "wait_s"), "learner_time": number(ln, "time"),
                "cpu": cpu_by_name(self.pids), "mono": time.monotonic()}

    def _fresh_point(self, after_wall: float) -> dict:
        """A point from stats messages sent after `after_wall` (wall time)."""
        self.service.wait(lambda: min(number(self.service.stats(s), "time") for s in ("replay", "learner"))
                          > after_wall, 30)
        return self._point()

    def step(self, actors: int, subscribers: int) -> dict:
        """One window with the pool as it is open: `actors` publishing, `subscribers` receiving weights."""
        b = self.budget
        stats_s = self.service.config.stats_interval_s
        drive_s = b.warmup_s + b.window_s + stats_s + 1.0  # the window must end before the actors stop
        results: list = []
        err: list = []

        def drive():
            try:
                results.extend(self.pool.drive(drive_s, self.steps_per_s, self.honour_flow))
            except Exception as exc:  # raised below, in the bench's thread
                err.append(exc)

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        time.sleep(b.warmup_s)
        try:
            with SampleProbe(self.service.sup.session, self.service.config.run) as probe:
                a = self._fresh_point(time.time())
                time.sleep(b.window_s)
                z = self._fresh_point(time.time())
        except RuntimeError as exc:  # no fresh stats within 30 s (1 024 actors on two cores did it once)
            driver.join(drive_s + 120)  # the pool answers its drive before anything else is asked of it
            raise Stalled(f"{actors} actors, {subscribers} subscribers: no fresh stats ({exc})") from exc
        driver.join(drive_s + 120)
        if err:
            raise err[0]
        if driver.is_alive():
            raise RuntimeError("the synthetic actors did not finish their window")
        t0, t1 = a["replay_time"], z["replay_time"]
        span = max(1e-9, t1 - t0)
        puts = [p for r in results for p in r["puts"]]
        in_window = [p for p in puts if t0 <= p[0] <= t1]
        lat = [p[1] for p in puts if p[0] >= t0]  # from the window on (after the warm-up)
        arrivals = {aid: got for r in results for aid, got in r["arrivals"].items()}
        if self.pull_s > 0:
            weights = pull_answers({aid: got for r in results for aid, got in r["asks"].items()}, arrivals, t0, t1,
                                   self.pull_s)
        else:
            weights = weights_arrivals(arrivals, t0, t1)
        weights_bytes = max(r["weights_bytes"] for r in results)
        message_bytes = results[0]["message_bytes"]
        accepted = (z["inserted"] - a["inserted"]) / span
        offered = actors * self.steps_per_s
        published = sum(p[2] for p in in_window) / span
        offered_msgs = sum(r["offered_messages"] for r in results)
        # accepted / offered, as two shares without the window's rounding to whole messages: the messages the
        # actors put of those their schedule called for (the whole drive), times the rows the replay stored of
        # those put within the replay's stats window (in flight at either end: about as many in as out)
        put_share = len(puts) / offered_msgs if offered_msgs else None
        # the same share over the replay's window only (by the slots' due times): the steady state, without the
        # warm-up in which the step's new sessions join; it is the criterion's
        put_due = sum(1 for p in puts if t0 <= p[4] <= t1)
        skipped_due = sum(1 for r in results for d in r["skipped"] if t0 <= d <= t1)
        window_put_share = put_due / (put_due + skipped_due) if put_due + skipped_due else None
        stored_share = min(1.0, accepted / published) if published > 0 else (None if offered else 0.0)
        mono = max(1e-9, z["mono"] - a["mono"])
        cpu = {k: (None if z["cpu"][k] is None or a["cpu"][k] is None else (z["cpu"][k] - a["cpu"][k]) / mono)
               for k in self.pids}
        d_updates = z["updates"] - a["updates"]
        return {
            "actors": actors,
            "subscribers": subscribers,
            "window_s": span,
            "offered_rows_per_s": offered,
            "published_rows_per_s": published,
            "accepted_rows_per_s": accepted,
            "put_share": put_share,
            "window_put_share": window_put_share,
            "skipped_in_window": skipped_due,
            "stored_share": stored_share,
            "accepted_share": window_put_share * stored_share
            if window_put_share is not None and stored_share is not None else None,
            "drive_accepted_share": put_share * stored_share if put_share is not None and stored_share is not None
            else None,
            "messages_per_s": accepted / self.service.config.actor.publish_batch,
            "transitions_bytes_per_s": accepted / self.service.config.actor.publish_batch * message_bytes,
            "message_bytes": message_bytes,
            "log_bytes_per_s": (z["log_bytes"] - a["log_bytes"]) / span,
            "put_latency_p50_s": _percentile(lat, 0.5),
            "put_latency_p99_s": _percentile(lat, 0.99),
            "put_latency_max_s": max(lat) if lat else None,
            "schedule_lateness_p99_s": _percentile([p[3] for p in puts if p[0] >= t0], 0.99),
            "deferred_by_flow": sum(r["deferred_flow"] for r in results),
            "deferred_by_backlog": sum(r["deferred_backlog"] for r in results),
            "resent_rows": sum(r["resent_rows"] for r in results),
            # the replay's own counts over the window: refused by admission, gaps waiting for a resend, ...
            "replay_counts": {k: z[k] - a[k] for k in REPLAY_COUNTERS},
            "replay_cpu": cpu["replay"],
            "router_cpu": cpu["router"],
            "learner_cpu": cpu["learner"],
            "synthetic_actors_cpu": cpu["synthetic_actors"],
            "learner_updates_per_s": d_updates / max(1e-9, z["learner_time"] - a["learner_time"]),
            "learner_wait_ms_per_update": 1e3 * (z["wait_s"] - a["wait_s"]) / d_updates if d_updates > 0 else None,
            "sample_latency_p50_ms": _ms(_percentile(probe.latencies, 0.5)),
            "sample_latency_p99_ms": _ms(_percentile(probe.latencies, 0.99)),
            "sample_probes": len(probe.latencies),
            "weights": weights,
            "weights_bytes": weights_bytes,
            "weights_bytes_per_s": weights["arrivals_per_s"] * weights_bytes,
        }


def _ms(x: float | None) -> float | None:
    return None if x is None else 1e3 * x


# ---------------------------------------------------------------------------------------------- ladders
def _ladder(run: CapacityRun, counts: tuple[int, ...], prefix: str, transitions: bool, passed, progress) -> dict:
    b = run.budget
    step_s = b.warmup_s + b.window_s + run.service.config.stats_interval_s + 2.0
    t_start = time.monotonic()
    steps: list[dict] = []
    stop = "ladder"  # why it stopped: a criterion ("accept", "latency", "arrivals"), sessions that would not
    # open ("open"), services that stopped reporting ("stalled"), the "budget", or its end
    opened, open_failed, stalled = 0, None, None
    for n in counts:
        if steps and time.monotonic() - t_start + step_s * (1 + n / 256) > b.phase_budget_s:
            stop = "budget"
            break
        if progress is not None:
            progress(f"{prefix}: {n}")
        try:
            run.pool.open([f"{prefix}{i}" for i in range(opened, n)], transitions=transitions)
        except RuntimeError as exc:  # the router took no more sessions: a limit too, recorded, not a crash
            log.warning("capacity %s %d: could not open the sessions (%s)", prefix, n, exc)
            open_failed = {"at": n, "error": str(exc)[:500]}
            stop = "open"
            break
        opened = n
        try:
            s = run.step(n if transitions else 0, n)
        except Stalled as exc:  # past capacity too: recorded, and the steps below it stand
            log.warning("capacity %s %d: %s", prefix, n, exc)
            stalled = {"at": n, "error": str(exc)[:500]}
            stop = "stalled"
            break
        why = passed(s)
        s["passed"] = not why
        steps.append(s)
        log.info("capacity %s %d: %s", prefix, n, "passed" if not why else f"failed ({why})")
        if why:
            stop = why
            break
    try:
        run.pool.close([f"{prefix}{i}" for i in range(opened)])
    except RuntimeError as exc:
        log.warning("capacity %s: closing the synthetic actors failed (%s)", prefix, exc)
    ok = [s for s in steps if s["passed"]]
    return {"steps": steps, "capacity": max((s["subscribers"] for s in ok), default=0),
            "reached": stop not in ("ladder", "budget"), "stopped_by": stop, "open_failed": open_failed,
            "stalled": stalled}


def _transitions_failed(s: dict) -> str:
    if s["accepted_share"] is None or s["accepted_share"] < ACCEPT_MIN:
        return "accept"
    if s["put_latency_p99_s"] is None or s["put_latency_p99_s"] > P99_MAX_S:
        return "latency"
    return ""


def _weights_failed(s: dict) -> str:
    share = s["weights"]["arrived_share"]
    return "arrivals" if share is None or share < ARRIVE_MIN else ""


def run_capacity(config: RunConfig, budget: CapacityBudget, steps_per_s: float = 100.0, honour_flow: bool = True,
                 progress=None, learner_nice: int = 0) -> dict:
    """Both ladders, the model and the projection; `progress(phase)` is called as each step begins;
    `learner_nice` (0-19) lowers the learner's CPU priority for the whole run."""
    if steps_per_s <= 0:
        raise ValueError(f"steps_per_s: expected > 0, got {steps_per_s}")
    check_nice("learner_nice", learner_nice)
    tmp = Path(tempfile.mkdtemp(prefix="mac-capacity-"))
    t0 = time.monotonic()
    try:
        with CapacityRun(config, budget, tmp, steps_per_s, honour_flow, learner_nice) as run:
            tr = _ladder(run, budget.transitions_ladder, "cap", True, _transitions_failed, progress)
            settle_s = run.settle()
            wt = _ladder(run, budget.weights_ladder, "w", False, _weights_failed, progress)
            cfg, nice_read = run.service.config, run.learner_nice_read
    finally:  # the durable log of every step
        shutil.rmtree(tmp, ignore_errors=True)
    for name, ladder in (("transitions", tr), ("weights", wt)):
        if not ladder["steps"]:  # nothing to fit a model to: say why rather than fail on an empty list
            raise RuntimeError(f"capacity: the {name} ladder measured no step (stopped by {ladder['stopped_by']}: "
                               f"{ladder['open_failed']})")
    out = summarise(tr, wt, budget, cfg, steps_per_s, honour_flow, time.monotonic() - t0)
    out.update(settle_s=settle_s, learner_nice=learner_nice, learner_threads_nice=nice_read["threads"],
               learner_autogroup_nice=nice_read["autogroup"])
    return out


def summarise(tr: dict, wt: dict, budget: CapacityBudget, cfg: RunConfig, steps_per_s: float, honour_flow: bool,
              elapsed_s: float) -> dict:
    """The results record: both ladders, the figures at capacity, the model and its projection."""
    t_steps, w_steps = tr["steps"], wt["steps"]
    at_cap = next((s for s in reversed(t_steps) if s["passed"]), t_steps[0])
    w_at_cap = next((s for s in reversed(w_steps) if s["passed"]), w_steps[0])
    periods = [s["weights"]["period_s"] for s in t_steps + w_steps if s["weights"]["period_s"]]
    broadcasts_per_s = 1.0 / statistics.median(periods) if periods else 0.0
    weights_bytes = max(s["weights_bytes"] for s in t_steps + w_steps)
    ceiling = max(s["weights_bytes_per_s"] for s in w_steps)
    constants = {"steps_per_s": steps_per_s, "publish_batch": cfg.actor.publish_batch,
                 "message_bytes": t_steps[0]["message_bytes"], "weights_bytes": weights_bytes,
                 "broadcasts_per_s": broadcasts_per_s, "cores": len(os.sched_getaffinity(0)),
                 "max_actors": cfg.replay.max_actors, "weights_ceiling_bytes_per_s": ceiling,
                 # measured only where arrivals fell short; a ladder that ran out of steps or of sessions the
                 # router would open ("open") carried all it was given: its most bytes/s are a lower bound
                 "weights_ceiling_kind": "measured" if wt["stopped_by"] == "arrivals" else "lower bound"}
    model = fit_model(t_steps, w_steps, constants)
    projection = project(model, PROJECT_TO)
    return {
        "budget": budget.name,
        "date": time.strftime("%Y-%m-%d"),
        "elapsed_s": elapsed_s,
        "steps_per_s_per_actor": steps_per_s,
        "publish_batch": cfg.actor.publish_batch,
        "obs_dim": cfg.obs_dim,
        "durable_log": True,
        "honour_flow": honour_flow,
        # how actors take weights: "push" (every broadcast to every actor) or "pull" (a query every period);
        # broadcasts_per_s below is the weights messages a second each actor receives (pull: 1 / its period)
        "weights_mode": "pull" if cfg.actor.weights_pull else "push",
        "weights_period_s": cfg.actor.weights_period_s if cfg.actor.weights_pull else None,
        "weights_dtype": cfg.learner.weights_dtype,
        "cores": constants["cores"],
        "actor_processes": budget.processes,
        "criteria": {"accept_min": ACCEPT_MIN, "put_latency_p99_max_s": P99_MAX_S, "arrive_min": ARRIVE_MIN},
        "transitions_steps": t_steps,
        "weights_steps": w_steps,
        "rows_per_s": [{"actors": s["actors"], "offered": s["offered_rows_per_s"],
                        "accepted": s["accepted_rows_per_s"]} for s in t_steps],
        "capacity_actors_transitions": tr["capacity"],
        "capacity_transitions_reached": tr["reached"],
        "capacity_transitions_stopped_by": tr["stopped_by"],
        "replay_cpu_at_capacity": at_cap["replay_cpu"],
        "router_cpu_at_capacity": at_cap["router_cpu"],
        "capacity_actors_weights": wt["capacity"],
        "capacity_weights_reached": wt["reached"],
        "capacity_weights_stopped_by": wt["stopped_by"],
        "open_failed": {"transitions": tr.get("open_failed"), "weights": wt.get("open_failed")},
        "stalled": {"transitions": tr.get("stalled"), "weights": wt.get("stalled")},
        "weights_bytes_per_s_at_capacity": w_at_cap["weights_bytes_per_s"],
        "weights_bytes": weights_bytes,
        "broadcasts_per_s": broadcasts_per_s,
        "learner_sample_latency": [{"actors": s["actors"], "wait_ms_per_update": s["learner_wait_ms_per_update"],
                                    "probe_p50_ms": s["sample_latency_p50_ms"],
                                    "probe_p99_ms": s["sample_latency_p99_ms"],
                                    "updates_per_s": s["learner_updates_per_s"]} for s in t_steps],
        "model": model,
        "model_capacity": capacity_estimate(model),
        "projection": projection,
        "bottleneck_at_1024": projection["1024"]["bottleneck"],
        "bottleneck_at_1024_limit_kind": projection["1024"]["bottleneck_limit_kind"],
    }
