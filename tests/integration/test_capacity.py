"""`mac bench --capacity` on a tiny budget: every field is there with sane types and ranges (speed is never
asserted), and the model's arithmetic holds; the real replay, router and learner run, with synthetic actors."""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from benchmarks.capacity import TINY, pull_answers, weights_arrivals
from benchmarks.capacity_model import fit_line
from common.config import load_config
from mac.bench import _print_capacity
from mac.cli import app


def _rate(x) -> bool:
    return isinstance(x, float | int) and math.isfinite(x) and x >= 0


def test_fit_line_and_arrivals():
    f = fit_line([1.0, 2.0, 4.0], [1.5, 2.5, 4.5])
    assert f["slope"] == pytest.approx(1.0) and f["intercept"] == pytest.approx(0.5)
    assert fit_line([2.0], [1.0]) == {"intercept": 0.0, "slope": 0.5, "points": 1}
    assert fit_line([1.0, 2.0], [3.0, 1.0])["slope"] == 0.0  # costs never fall with load: flat
    # broadcasts 1 s apart; subscriber b misses version 2 and gets version 3 late
    arrivals = {"a": [(1, 10.0), (2, 11.0), (3, 12.0), (4, 13.0)],
                "b": [(1, 10.1), (3, 13.5), (4, 13.2)]}
    w = weights_arrivals(arrivals, 10.0, 14.0)
    assert w["period_s"] == pytest.approx(1.0) and w["broadcasts_counted"] == 4
    assert w["arrived_share"] == pytest.approx(6 / 8)
    # pulling actors, a 1 s period: a's asks answered in time; b's second late, its third never
    asks = {"a": [[10.0, 10.1], [11.0, 11.2], [12.0, 12.05]], "b": [[10.5, 10.6], [11.5, 12.9], [12.5, None]],
            "c": [[13.5, 13.6]]}  # after t1 - period: not counted
    p = pull_answers(asks, {"a": [(3, 10.1)], "b": [(3, 10.6)]}, 10.0, 14.0, 1.0)
    assert p["mode"] == "pull" and p["broadcasts_counted"] == 6 and p["arrived_share"] == pytest.approx(4 / 6)
    assert p["arrivals_per_s"] == pytest.approx(0.5) and p["broadcasts_per_s"] == 1.0


@pytest.mark.slow
def test_capacity_tiny_budget(tmp_path, capsys, monkeypatch):
    """Through the CLI (`mac bench --capacity --quick --json --out DIR --learner-nice 5`, its quick budget made the
    tiny one)."""
    import benchmarks.capacity

    monkeypatch.setattr(benchmarks.capacity, "QUICK", TINY)
    temp = Path(tempfile.gettempdir())
    before = set(temp.glob("mac-capacity-*"))
    result = CliRunner().invoke(app, ["bench", "--capacity", "--quick", "--json", "--out", str(tmp_path),
                                         "--learner-nice", "5"])
    assert result.exit_code == 0, result.output
    assert set(temp.glob("mac-capacity-*")) <= before  # its run folder (the durable log) is gone
    r = json.loads((tmp_path / "capacity.json").read_text())
    assert r["budget"] == "tiny" and json.loads(result.stdout.strip().splitlines()[-1]) == r
    assert (tmp_path / "capacity.png").stat().st_size > 10_000

    ts, ws = r["transitions_steps"], r["weights_steps"]
    assert [s["actors"] for s in ts] == list(TINY.transitions_ladder[:len(ts)]) and ts
    assert [s["subscribers"] for s in ws] == list(TINY.weights_ladder[:len(ws)]) and ws
    assert r["durable_log"] is True and r["obs_dim"] == load_config(None).obs_dim
    assert r["weights_mode"] == "push" and r["weights_period_s"] is None and r["weights_dtype"] == "float32"
    # every thread of the learner, and its session group where the kernel has them, read back the niceness asked
    assert r["learner_nice"] == 5 and r["learner_threads_nice"] == [5]
    assert r["learner_autogroup_nice"] in (5, None) and r["actor_processes"] == TINY.processes
    assert _rate(r["settle_s"]) and r["settle_s"] < 60  # between the ladders the learner updated again
    for s in ts:
        assert s["offered_rows_per_s"] == pytest.approx(s["actors"] * r["steps_per_s_per_actor"])
        assert s["accepted_rows_per_s"] > 0, "the replay stored nothing from the synthetic actors"
        assert 0 < s["accepted_share"] <= 1.5 and 0 <= s["put_latency_p99_s"] < 60
        # the criterion's share is the window's (by the slots' due times); the whole drive's is kept beside it
        assert 0 < s["window_put_share"] <= 1 and s["skipped_in_window"] >= 0
        assert s["accepted_share"] == pytest.approx(s["window_put_share"] * s["stored_share"])
        assert s["drive_accepted_share"] == pytest.approx(s["put_share"] * s["stored_share"])
        assert s["log_bytes_per_s"] > 0  # the durable log was on and written
        for key in ("replay_cpu", "router_cpu", "learner_cpu", "learner_updates_per_s", "weights_bytes_per_s"):
            assert _rate(s[key]), (key, s[key])
        assert s["message_bytes"] > 64 * r["obs_dim"] * 4 * 2  # obs and next obs of 64 rows at least
        # the numbered streams are what the replay expects: nothing refused, lost or waiting for a resend
        counts = s["replay_counts"]
        assert counts["rejected"] == counts["rejected_quota"] == counts["lost"] == counts["out_of_order"] == 0, counts
    for s in ws:
        assert s["actors"] == 0 and s["accepted_rows_per_s"] == 0
        assert s["weights"]["broadcasts_seen"] > 0 and 0 <= s["weights"]["arrived_share"] <= 1
    assert r["rows_per_s"] == [{"actors": s["actors"], "offered": s["offered_rows_per_s"],
                                "accepted": s["accepted_rows_per_s"]} for s in ts]

    assert isinstance(r["capacity_actors_transitions"], int) and 0 <= r["capacity_actors_transitions"] <= 2
    assert isinstance(r["capacity_actors_weights"], int) and 0 <= r["capacity_actors_weights"] <= 2
    assert isinstance(r["capacity_transitions_reached"], bool) and isinstance(r["capacity_weights_reached"], bool)
    assert _rate(r["replay_cpu_at_capacity"]) and _rate(r["router_cpu_at_capacity"])
    assert r["weights_bytes"] > 100_000 and r["broadcasts_per_s"] > 0  # a 400-300 actor: ~0.6 MB a broadcast
    assert len(r["learner_sample_latency"]) == len(ts)

    m = r["model"]
    per = m["per_actor"]
    assert per["messages_per_s"] == pytest.approx(r["steps_per_s_per_actor"] / r["publish_batch"])
    assert per["bytes_per_s"] == pytest.approx(per["messages_per_s"] * m["per_message"]["bytes"])
    assert per["weights_bytes_per_s"] == pytest.approx(r["weights_bytes"] * r["broadcasts_per_s"])
    assert m["per_message"]["replay_cpu_s"] >= 0 and m["per_message"]["router_cpu_s"] >= 0
    assert set(m["limits"]) == {"replay_cpu", "router_cpu", "weights_bandwidth", "replay_actor_ids"}
    assert set(r["projection"]) == {"64", "256", "1024"}
    for n, p in r["projection"].items():
        assert p["actors"] == int(n) and p["bottleneck"] in m["limits"]
        assert p["demand"]["weights_bandwidth"] == pytest.approx(int(n) * per["weights_bytes_per_s"])
        assert p["utilisation"]["replay_actor_ids"] == pytest.approx(int(n) / m["limits"]["replay_actor_ids"])
        assert p["bottleneck"] == max(p["utilisation"], key=p["utilisation"].get)
    assert r["bottleneck_at_1024"] == r["projection"]["1024"]["bottleneck"]
    assert r["bottleneck_at_1024_limit_kind"] == m["limit_kinds"][r["bottleneck_at_1024"]]
    # the router's bytes/s are a measured ceiling only where arrivals fell short, a lower bound otherwise
    assert m["limit_kinds"]["weights_bandwidth"] == ("measured" if r["capacity_weights_stopped_by"] == "arrivals"
                                                     else "lower bound")
    # demand grows with the actors
    assert r["projection"]["1024"]["demand"]["replay_cpu"] >= r["projection"]["64"]["demand"]["replay_cpu"]

    capsys.readouterr()
    _print_capacity(r)  # the table `mac bench --capacity` prints without --json
    printed = capsys.readouterr().out
    assert f"bottleneck at 1024 actors: {r['bottleneck_at_1024']}" in printed and "projected at 256 actors" in printed
    assert "learner at nice 5" in printed


def test_learner_nice_out_of_range_is_refused_before_anything_starts(tmp_path):
    from benchmarks.capacity import run_capacity

    with pytest.raises(ValueError, match="learner_nice"):
        run_capacity(load_config(None), TINY, learner_nice=20)
    result = CliRunner().invoke(app, ["bench", "--capacity", "--quick", "--learner-nice", "-1"])
    assert result.exit_code != 0 and "learner-nice" in result.output


@pytest.mark.slow
def test_synthetic_actor_resends_what_the_replay_refused(tmp_path):
    """A replay whose per-actor rate limit refuses some batches: the synthetic actor resends them, so the
    replay's stream for it goes on without loss (a refused batch would otherwise hold back every later one)."""
    from benchmarks.figures import ServiceRun
    from benchmarks.synthetic_actors import ActorPool
    from common.stats import number

    cfg = load_config(None)
    with ServiceRun(cfg, [("replay", "0")], tmp_path, "resend", replay={"snapshot_interval_s": 0.0,
                                                                          "max_rows_per_s_per_actor": 100.0}) as run:
        pool = ActorPool(run.config.listen, run.config.run, cfg.obs_dim, cfg.state_dim, 64, 20_000, processes=1)
        try:
            pool.open(["r0"], transitions=True)
            # its first put is made at open, before any drive (a publisher's first put is its dearest)
            run.wait(lambda: number(run.stats("replay"), "total_inserted") == 64, 10)
            # 400 rows/s against a bucket of 100 rows/s (burst 200): most batches are refused at first
            out = pool.drive(6.0, 400.0, honour_flow=True)[0]
        finally:
            pool.stop()
        run.wait(lambda: number(run.stats("replay"), "rejected_rate") > 0, 10)
        st = run.stats("replay")
    assert out["resent_rows"] > 0, out
    # the burst holds 3 batches; the 4th is refused and every later one waits behind its gap: past 3 only by resends
    assert number(st, "lost") == 0 and number(st, "total_inserted") >= 64 * 4, st


def test_a_ladder_whose_sessions_will_not_open_stops_there_and_reports_it():
    """The router refusing more client sessions is a limit of its own: the ladder records where and why and
    returns what it measured below it, instead of the whole bench ending with no figures."""
    from types import SimpleNamespace

    from benchmarks.capacity import _ladder

    class Pool:
        def __init__(self):
            self.closed = []

        def open(self, ids, transitions):
            if len(ids) + sum(1 for _ in self.closed) > 2:  # the third session is refused
                raise RuntimeError("synthetic actor process 0: open: ZError: Unable to connect")
            self.closed.extend(ids)

        def close(self, ids):
            pass

    run = SimpleNamespace(budget=TINY, service=SimpleNamespace(config=SimpleNamespace(stats_interval_s=0.0)),
                          pool=Pool(), step=lambda actors, subscribers: {"subscribers": subscribers})
    out = _ladder(run, (1, 2, 4), "w", False, lambda s: "", None)
    assert out["stopped_by"] == "open" and out["reached"] and out["capacity"] == 2
    assert out["open_failed"]["at"] == 4 and "Unable to connect" in out["open_failed"]["error"]
    assert [s["subscribers"] for s in out["steps"]] == [1, 2]


def test_a_ladder_whose_services_stop_reporting_stops_there_and_reports_it():
    """A step after which the replay and the learner send no fresh stats (the host swamped) ends the ladder as a
    limit found, with what was measured below it, instead of the whole bench ending with no figures."""
    from types import SimpleNamespace

    from benchmarks.capacity import Stalled, _ladder

    def step(actors, subscribers):
        if actors > 2:
            raise Stalled(f"{actors} actors, {subscribers} subscribers: no fresh stats")
        return {"subscribers": subscribers}

    pool = SimpleNamespace(open=lambda ids, transitions: None, close=lambda ids: None)
    run = SimpleNamespace(budget=TINY, service=SimpleNamespace(config=SimpleNamespace(stats_interval_s=0.0)),
                          pool=pool, step=step)
    out = _ladder(run, (1, 2, 4, 8), "cap", True, lambda s: "", None)
    assert out["stopped_by"] == "stalled" and out["reached"] and out["capacity"] == 2
    assert out["stalled"]["at"] == 4 and "no fresh stats" in out["stalled"]["error"] and out["open_failed"] is None
    assert [s["subscribers"] for s in out["steps"]] == [1, 2]


class _SlowActor:
    """What `drive` needs of a synthetic actor, with a put that takes `put_s` (a unit test of the schedule)."""

    def __init__(self, put_s: float):
        self.pub, self.put_s, self.puts = object(), put_s, 0

    def maybe_resend(self) -> int:
        return 0

    def held_back(self) -> str:
        return ""

    def publish(self, rows) -> float:
        time.sleep(self.put_s)
        self.puts += 1
        return self.put_s


@pytest.mark.parametrize("put_s", [0.0, 0.035])
def test_drive_accounts_for_every_slot_put_or_skipped_by_its_due_time(put_s):
    """A loop that cannot keep its schedule (puts of 35 ms against a 10 ms period) skips slots rather than
    catching up: each skipped slot is recorded by its due wall time, so puts and skipped slots together are the
    schedule; a loop that keeps up skips none before the end."""
    from benchmarks.synthetic_actors import drive

    a = _SlowActor(put_s)
    start = time.time()
    out = drive([a], list(range(64)), seconds=0.6, steps_per_s=6400.0, honour_flow=True)  # a 10 ms period
    end = time.time()
    dues = [p[4] for p in out["puts"]] + out["skipped"]
    assert len(out["puts"]) == a.puts and all(start - 0.01 <= d <= end for d in dues)
    assert abs(len(dues) - out["offered_messages"]) <= 2, (len(dues), out["offered_messages"])
    if put_s:
        assert len(out["skipped"]) > len(out["puts"])  # about 3 of every 4 slots
    else:
        assert len(out["skipped"]) <= 1 and len(out["puts"]) >= out["offered_messages"] - 2


def test_a_pool_whose_sessions_fail_to_open_still_answers_each_command_with_its_own_reply():
    """Every process answers every command: when opening fails in each of two processes (no router there), both
    failures are reported, and the next commands read their own replies, not the failed opens' (a ladder step the
    router refused once left the pool answering every later command with a stale error)."""
    from benchmarks.synthetic_actors import ActorPool
    from common.wire import bus

    cfg = load_config(None)
    pool = ActorPool(bus.free_tcp_endpoint(), "nobody", cfg.obs_dim, cfg.state_dim, 64, 1024, processes=2)
    try:
        with pytest.raises(RuntimeError) as failed:
            pool.open(["a0", "a1"], transitions=True)
        assert "process 0" in str(failed.value) and "process 1" in str(failed.value)
        pool.close(["a0", "a1"])  # nothing opened: each process answers this close, not the open
        out = pool.drive(0.2, 100.0, honour_flow=True)
        assert len(out) == 2 and all(r["puts"] == [] for r in out)
    finally:
        pool.stop()
