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
