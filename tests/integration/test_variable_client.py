"""The actors' variable client (common.service.WeightsClient) on a real bus: it takes weights at the configured
period, never an older version than it holds, and a late joiner gets the latest weights by query."""

from __future__ import annotations

import time

import numpy as np

from common.config import load_config
from common.service import ServiceShell, WeightsClient
from common.wire import bus, protocol
from tests.integration.conftest import wait_until, write_config

SHAPES = {"w": (3, 2), "b": (2,)}


def _weights(v: float) -> dict:
    return {k: np.full(s, v, np.float32) for k, s in SHAPES.items()}


def test_weights_are_taken_at_the_period_and_never_go_back(tmp_path, router, endpoint):
    cfg = load_config(write_config(tmp_path, endpoint, run="vc"))
    keys = protocol.Keys("vc")
    with bus.open_session(mode="client", connect=[endpoint]) as learner:
        pub = learner.declare_publisher(keys.weights)
        shell = ServiceShell("actor", "0", cfg, [endpoint], install_signals=False)
        try:
            client = WeightsClient(shell, SHAPES, period_s=0.5)
            time.sleep(0.5)
            pub.put(protocol.encode_weights(5, _weights(5)))
            got = wait_until(lambda: client.take(), 10, "the first weights")
            assert got[0] == 5 and np.all(got[1]["w"] == 5)
            taken_at, takes = [time.monotonic()], [5]
            # the learner publishes a newer version every 20 ms, and an older one in between (a stale resend)
            deadline = time.monotonic() + 2.6
            v = 5
            while time.monotonic() < deadline:
                v += 1
                pub.put(protocol.encode_weights(v, _weights(v)))
                pub.put(protocol.encode_weights(v - 3, _weights(v - 3)))
                t = client.take()
                if t is not None:
                    takes.append(t[0])
                    taken_at.append(time.monotonic())
                    assert np.all(t[1]["w"] == t[0])  # the tensors of the version it names
                time.sleep(0.02)
            gaps = np.diff(taken_at)
            assert len(takes) >= 4 and (gaps >= 0.5 - 0.02).all()  # about every 0.5 s, never more often
            assert all(b > a for a, b in zip(takes, takes[1:], strict=False))  # strictly newer each time
            assert takes[-1] >= v - 60  # and it keeps up: the newest within about a period (or two) of it
        finally:
            shell.close()


def test_a_late_joiner_gets_the_latest_weights_by_query(tmp_path, router, endpoint):
    cfg = load_config(write_config(tmp_path, endpoint, run="vq"))
    keys = protocol.Keys("vq")
    latest = protocol.encode_weights(42, _weights(42))
    with bus.open_session(mode="client", connect=[endpoint]) as learner:
        q = learner.declare_queryable(keys.weights, lambda query: query.reply(query.key_expr, latest))
        time.sleep(0.3)
        shell = ServiceShell("actor", "1", cfg, [endpoint], install_signals=False)
        try:
            client = WeightsClient(shell, SHAPES)
            got = wait_until(lambda: client.take(), 10, "weights by query")
            assert got[0] == 42 and client.version == 42
        finally:
            shell.close()
            q.undeclare()


def test_a_pulling_client_asks_once_a_period_and_never_sees_a_broadcast(tmp_path, router, endpoint):
    """`actor.weights_pull`: no subscriber (a broadcast never reaches it), one query a period, each answer taken
    at the first call after it came, never an older version."""
    cfg = load_config(write_config(tmp_path, endpoint, run="vp"))
    keys = protocol.Keys("vp")
    answered: list[int] = []
    askers: set = set()

    def answer(query) -> None:
        v = 10 + len(answered)  # a newer version at every query, as a learner that keeps updating
        answered.append(v)
        info = query.source_info  # the learner's per-querier limit keys on this: never "anonymous"
        askers.add(str(info.source_id.zid) if info is not None and info.source_id is not None else None)
        query.reply(query.key_expr, protocol.encode_weights(v, _weights(v)))

    with bus.open_session(mode="client", connect=[endpoint]) as learner:
        q = learner.declare_queryable(keys.weights, answer)
        pub = learner.declare_publisher(keys.weights)
        time.sleep(0.3)
        shell = ServiceShell("actor", "2", cfg, [endpoint], install_signals=False)
        try:
            client = WeightsClient(shell, SHAPES, period_s=0.4, pull=True)
            takes, taken_at = [], []
            deadline = time.monotonic() + 2.5
            while time.monotonic() < deadline:
                pub.put(protocol.encode_weights(999, _weights(999)))  # a broadcast: not for a pulling client
                t = client.take()
                if t is not None:
                    takes.append(t[0])
                    taken_at.append(time.monotonic())
                    assert np.all(t[1]["w"] == t[0])
                time.sleep(0.01)
            assert 999 not in takes and len(takes) >= 4, takes
            assert all(b > a for a, b in zip(takes, takes[1:], strict=False))
            assert (np.diff(taken_at) >= 0.4 - 0.02).all()
            # one query a period (about 2.5 / 0.4 of them, not one per call)
            assert len(takes) <= client.queries <= 2.5 / 0.4 + 2 and len(answered) == client.queries
            assert askers == {str(shell.session.info.zid())}
        finally:
            shell.close()
            q.undeclare()


def test_a_pulling_client_needs_a_period_the_learner_answers():
    import pytest

    from common.config import ConfigError

    with pytest.raises(ConfigError, match="weights_pull"):
        load_config(None, {"actor.weights_pull": True})  # period 0: a query at every step
    with pytest.raises(ConfigError, match="weights_pull"):
        load_config(None, {"actor.weights_pull": True, "actor.weights_period_s": 0.2})  # over 2 queries/s
    assert load_config(None, {"actor.weights_pull": True, "actor.weights_period_s": 1.0}).actor.weights_pull


def test_pulling_synthetic_actors_ask_at_their_period_and_record_the_answers(router, endpoint):
    """The capacity bench's synthetic actors in pull mode, against a real queryable on a real router."""
    from benchmarks.capacity import pull_answers
    from benchmarks.synthetic_actors import ActorPool

    latest = protocol.encode_weights(7, _weights(7))
    with bus.open_session(mode="client", connect=[endpoint]) as learner:
        q = learner.declare_queryable(protocol.Keys("sp").weights, lambda query: query.reply(query.key_expr, latest))
        pool = ActorPool(endpoint, "sp", 65, 0, 64, 1024, processes=1, pull_s=0.5)
        try:
            pool.open(["p0", "p1"], transitions=False)
            t0 = time.time()
            out = pool.drive(2.2, 100.0, honour_flow=True)[0]
            t1 = time.time()
        finally:
            pool.stop()
            q.undeclare()
    asks = out["asks"]
    assert set(asks) == {"p0", "p1"} and all(4 <= len(a) <= 5 for a in asks.values()), asks
    assert all(b is not None and 0 <= b - a < 0.5 for got in asks.values() for a, b in got)
    assert all(v == 7 for got in out["arrivals"].values() for v, _ in got)
    w = pull_answers(asks, out["arrivals"], t0, t1, 0.5)
    assert w["mode"] == "pull" and w["arrived_share"] == 1.0 and w["broadcasts_counted"] >= 6
