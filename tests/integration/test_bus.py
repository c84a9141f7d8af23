"""Real Zenoh sessions on loopback, multicast off: protocol messages over put/subscribe and get/queryable."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zenoh

from common.agent.spec import OBS_DIM
from common.wire import bus
from common.wire import protocol as P
from common.wire.protocol import TransitionBatch
from tests import batches

pytestmark = pytest.mark.timeout(60)
OBS, ACT = OBS_DIM, P.ACT_DIM
KEYS = P.Keys("itest")
BLOCK = zenoh.CongestionControl.BLOCK  # Zenoh puts default to DROP under congestion


def make_batch(n: int, seed: int = 0) -> TransitionBatch:
    return batches.make_batch(n, seed, OBS, ACT, policy_version=3)

class Inbox:
    """Collects payloads from a Zenoh callback without blocking it; tests wait on ``expect``."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def expect(self, n: int, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
        with self._cond:
            if not self._cond.wait_for(lambda: len(self.items) >= n, timeout_s):
                raise TimeoutError(f"expected {n} messages within {timeout_s} s, got {len(self.items)}")
            return list(self.items)


@pytest.fixture
def two_peers():
    endpoint = bus.free_tcp_endpoint()
    server = bus.open_session(mode="peer", listen=[endpoint])
    client = bus.open_session(mode="peer", connect=[endpoint])
    yield server, client
    client.close()
    server.close()


@pytest.fixture
def star():
    """A router session with two client sessions, the deployment layout."""
    endpoint = bus.free_tcp_endpoint()
    router = bus.open_session(mode="router", listen=[endpoint])
    a = bus.open_session(mode="client", connect=[endpoint])
    b = bus.open_session(mode="client", connect=[endpoint])
    yield a, b
    b.close()
    a.close()
    router.close()


def test_config_is_explicit_and_loopback_only():
    cfg = bus.zenoh_config(mode="peer")
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    ep = bus.free_tcp_endpoint()
    assert ep.startswith("tcp/127.0.0.1:") and int(ep.rsplit(":", 1)[1]) > 0
    cfg = bus.zenoh_config(mode="router", listen=[ep], overrides={"scouting/gossip/enabled": False})
    assert json.loads(cfg.get_json("listen/endpoints")) == [ep]
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    with pytest.raises(ValueError, match="client mode needs"):
        bus.zenoh_config(mode="client")
    with pytest.raises(ValueError, match="mode"):
        bus.zenoh_config(mode="mesh")
    with pytest.raises(ValueError, match="endpoints like"):
        bus.zenoh_config(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="list of endpoints"):
        bus.zenoh_config(connect="tcp/127.0.0.1:7447")


def test_a_router_takes_hundreds_of_client_sessions():
    """Zenoh's shared-memory handshake (on by default) made a router refuse its 352nd client session; with it off a
    router takes the replay's actors and more (Zenoh's own default cap is 1 000)."""
    endpoint = bus.free_tcp_endpoint()
    cfg = bus.zenoh_config(mode="router", listen=[endpoint])
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(cfg.get_json("transport/unicast/max_sessions")) == bus.ROUTER_MAX_SESSIONS >= 2048
    router = bus.open_session(mode="router", listen=[endpoint])
    clients = []
    try:
        for _ in range(400):
            clients.append(bus.open_session(mode="client", connect=[endpoint]))
        got = Inbox()
        sub = clients[0].declare_subscriber(KEYS.stats("probe", "0"), got)
        pub = clients[-1].declare_publisher(KEYS.stats("probe", "0"), congestion_control=BLOCK)
        bus.wait_matched(pub, KEYS.stats("probe", "0"))
        pub.put(b"hello")  # the 400th session still reaches the first through the router
        assert got.expect(1)[0][1] == b"hello"
        sub.undeclare()
    finally:
        for c in clients:
            c.close()
        router.close()


def test_transitions_put_subscribe_round_trip(two_peers):
    replay, actor = two_peers
    inbox = Inbox()
    sub = replay.declare_subscriber(KEYS.transitions_all, inbox)
    key = KEYS.transitions("a0")
    bus.wait_for_subscriber(actor, key, timeout_s=5.0)
    batches = [make_batch(64, seed=i) for i in range(3)]
    for b in batches:
        actor.put(key, P.encode_transitions("a0", b), congestion_control=BLOCK)
    got = inbox.expect(3)
    for (k, payload), sent in zip(got, batches, strict=True):
        assert KEYS.actor_of(k) == "a0"
        actor_id, batch = P.decode_transitions(payload, OBS, ACT)
        assert actor_id == "a0"
        for f in P.FIELD_NAMES:
            np.testing.assert_array_equal(getattr(batch, f), getattr(sent, f))
    sub.undeclare()


def _sample_server(session, ready: bool):
    """A replay-style queryable: decodes the request and replies inside ``with query``."""
    stored = make_batch(200, seed=7)
    rng = np.random.default_rng(0)

    def on_query(query) -> None:
        with query:
            try:
                req = P.decode_sample_request(query.payload.to_bytes() if query.payload else b"")
            except P.ProtocolError as exc:
                query.reply_err(str(exc))
                return
            batch = stored.select(rng.integers(0, 200, req.n)) if ready else None
            query.reply(KEYS.replay_sample, P.encode_sample_reply(req.request_id, batch, "rate limited"))

    return session.declare_queryable(KEYS.replay_sample, on_query)


@pytest.mark.parametrize("ready", [True, False])
def test_sample_get_queryable_round_trip(two_peers, ready):
    replay, learner = two_peers
    queryable = _sample_server(replay, ready)
    bus.wait_for_queryable(learner, KEYS.replay_sample, timeout_s=5.0)
    for request_id in range(3):
        replies = list(learner.get(KEYS.replay_sample, payload=P.encode_sample_request(64, request_id), timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
        reply = P.decode_sample_reply(replies[0].ok.payload, OBS, ACT)  # ZBytes accepted as is
        assert reply.request_id == request_id
        if ready:
            assert len(reply.batch) == 64 and reply.batch.obs.shape == (64, OBS)
        else:
            assert reply.batch is None and reply.reason == "rate limited"
    bad = list(learner.get(KEYS.replay_sample, payload=b"\x00garbage", timeout=5.0))
    assert len(bad) == 1 and bad[0].err is not None and "msgpack" in bad[0].err.payload.to_string()
    queryable.undeclare()


def test_liveliness_and_stats_through_a_router(star):
    replay, watcher = star
    inbox = Inbox()
    sub = watcher.declare_subscriber(KEYS.stats_all, inbox)
    token = replay.liveliness().declare_token(KEYS.alive("replay", "r0"))
    found = bus.wait_for_liveliness(watcher, KEYS.alive_all, timeout_s=5.0)
    assert KEYS.service_and_id(found) == ("replay", "r0")
    stats_key = KEYS.stats("replay", "r0")
    bus.wait_for_subscriber(replay, stats_key, timeout_s=5.0)
    replay.put(stats_key, P.encode_stats("replay", "r0", {"size": 10, "rate": 1.5, "lag": [0, 1, 2]}),
               congestion_control=BLOCK)
    [(key, payload)] = inbox.expect(1)
    assert KEYS.service_and_id(key) == ("replay", "r0")
    assert P.decode_stats(payload).fields == {"size": 10, "rate": 1.5, "lag": [0, 1, 2]}
    token.undeclare()
    sub.undeclare()


def test_weights_and_control_through_a_router(star):
    learner, actor = star
    inbox = Inbox()
    subs = [actor.declare_subscriber(KEYS.weights, inbox), actor.declare_subscriber(KEYS.control, inbox)]
    tensors = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(2, np.float32)}
    bus.wait_for_subscriber(learner, KEYS.weights, timeout_s=5.0)
    bus.wait_for_subscriber(learner, KEYS.control, timeout_s=5.0)
    learner.put(KEYS.weights, P.encode_weights(5, tensors), congestion_control=BLOCK)
    learner.put(KEYS.control, P.encode_control("shutdown"), congestion_control=BLOCK)
    got = dict(inbox.expect(2))
    version, weights = P.decode_weights(got[KEYS.weights], {"w": (2, 3), "b": (2,)})
    assert version == 5 and np.array_equal(weights["w"], tensors["w"])
    assert P.decode_control(got[KEYS.control]) == "shutdown"
    for s in subs:
        s.undeclare()


def test_waits_time_out_when_nothing_matches(two_peers):
    _, client = two_peers
    with pytest.raises(TimeoutError, match="queryable"):
        bus.wait_for_queryable(client, "mac/itest/nobody/home", timeout_s=0.2)
    with pytest.raises(TimeoutError, match="subscriber"):
        bus.wait_for_subscriber(client, "mac/itest/nobody/home", timeout_s=0.2)
    with pytest.raises(TimeoutError, match="liveliness"):
        bus.wait_for_liveliness(client, "mac/itest/alive/nobody/x", timeout_s=0.2)
