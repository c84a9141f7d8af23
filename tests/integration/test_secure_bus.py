"""A locked bus: real Zenoh sessions on loopback, a router with mutual TLS and access control.

"Not delivered" is checked after a legitimate message on the same path has arrived (so the path is
up), behind a fence where one exists (a later allowed put from the same session, which Zenoh delivers
in order), and then for a further quiet second.
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager

import pytest
import zenoh

from common.wire import bus, certs
from common.wire import protocol as P
from tests.integration.test_bus import Inbox as BusInbox

pytestmark = pytest.mark.timeout(60)
RUN = "sec"
ACTORS = ["0", "1"]
K = P.Keys(RUN)
BLOCK = zenoh.CongestionControl.BLOCK
QUIET_S = 1.0


class Inbox(BusInbox):
    """Samples from a Zenoh callback (never blocks it); tests wait on a condition over them."""

    def wait(self, pred, timeout_s: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.items), timeout_s)

    def expect(self, key: str, payload: bytes, timeout_s: float = 5.0) -> None:
        if not self.wait(lambda items: (key, payload) in items, timeout_s):
            raise AssertionError(f"{key} {payload!r} not delivered within {timeout_s} s; got {self.items}")

    def forged(self) -> list[tuple[str, bytes]]:
        with self._cond:
            return [(k, p) for k, p in self.items if p.startswith(b"forged")]


def quiet(*inboxes: Inbox, seconds: float = QUIET_S) -> list[tuple[str, bytes]]:
    """Wait ``seconds``, then return every forged message any inbox holds (expected: none)."""
    time.sleep(seconds)
    return [m for inbox in inboxes for m in inbox.forged()]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    base = tmp_path_factory.mktemp("pki")
    return certs.make_certs(base / "bus", len(ACTORS), run=RUN), certs.make_certs(base / "other", 1)


def _router(ids, acl, **kw):
    endpoint = bus.free_tls_endpoint()
    session = bus.open_session(mode="router", listen=[endpoint], tls=ids["router"].tls, access_control=acl, **kw)
    return endpoint, session


@pytest.fixture(scope="module")
def secure(pki):
    """The production layout: mTLS router with acl_config(RUN, ACTORS)."""
    ids, _ = pki
    endpoint, router = _router(ids, bus.acl_config(RUN, ACTORS))
    yield endpoint, router, ids
    router.close()


@pytest.fixture(scope="module")
def leaky(pki):
    """The same ACL, except actor-0 is told of every subscriber: its client then sends every put to the
    router (a client drops puts nobody it knows of subscribes to), so the router's ingress rules alone
    decide, as for a hostile client that ignores what it is told."""
    ids, _ = pki
    acl = bus.acl_config(RUN, ACTORS)
    acl["rules"].append({"id": "leak", "permission": "allow", "flows": ["egress"],
                         "messages": ["declare_subscriber"], "key_exprs": [f"{K.prefix}/**"]})
    next(p for p in acl["policies"] if p["subjects"] == ["actor-0"])["rules"].append("leak")
    endpoint, router = _router(ids, acl)
    yield endpoint, router, ids
    router.close()


@contextmanager
def clients(endpoint: str, ids, *names: str):
    sessions = []
    try:
        for name in names:
            sessions.append(bus.open_session(mode="client", connect=[endpoint], tls=ids[name].tls))
        yield sessions
    finally:
        for s in reversed(sessions):
            s.close()


@contextmanager
def subscribed(session, key: str):
    inbox = Inbox()
    sub = session.declare_subscriber(key, inbox)
    try:
        yield inbox
    finally:
        sub.undeclare()


# ------------------------------------------------------------------------------------------- config


def test_secure_config_is_tls_only_with_mtls(pki):
    ids, _ = pki
    tls = ids["actor-0"].tls
    ep = bus.free_tls_endpoint()
    cfg = bus.zenoh_config(mode="client", connect=[ep], tls=tls, max_message_size=1 << 20)
    assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(cfg.get_json("transport/link/tls/connect_certificate")) == tls.cert
    assert json.loads(cfg.get_json("transport/link/tls/root_ca_certificate")) == tls.ca
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == 1 << 20
    with pytest.raises(ValueError, match="tls/ endpoints only"):
        bus.zenoh_config(mode="client", connect=[bus.free_tcp_endpoint()], tls=tls)
    with pytest.raises(ValueError, match="tls/ endpoints only"):
        bus.zenoh_config(mode="router", listen=[ep, bus.free_tcp_endpoint()], tls=tls)
    with pytest.raises(ValueError, match="missing file"):
        bus.zenoh_config(mode="client", connect=[ep], tls=bus.TlsFiles(tls.ca, tls.cert, "/nonexistent.key"))
    with pytest.raises(ValueError, match="max_message_size"):
        bus.zenoh_config(mode="client", connect=[ep], max_message_size=10)
    acl = bus.acl_config(RUN, ACTORS)
    cfg = bus.zenoh_config(mode="router", listen=[ep], tls=ids["router"].tls, access_control=acl)
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    assert {s["id"] for s in acl["subjects"]} == {"router", "replay", "learner", "evaluator", "operator", "actor-0",
                                                  "actor-1"}


# ------------------------------------------------------------------------------------- who connects


def _bad_credentials(kind: str, endpoint: str, ids, other) -> tuple[str, dict]:
    """(endpoint, zenoh_config kwargs) of a client that must not get onto the bus."""
    ours_ca = str(ids["router"].ca)
    if kind == "no certificate":  # TLS that trusts our CA, no client certificate
        return endpoint, {"overrides": {"transport/link/tls/root_ca_certificate": ours_ca}}
    if kind == "another CA":
        return endpoint, {"tls": other["actor-0"].tls}
    if kind == "another CA's certificate":  # trusts our router, presents a same-named foreign certificate
        foreign = other["actor-0"]
        return endpoint, {"tls": bus.TlsFiles(ca=ours_ca, cert=str(foreign.cert), key=str(foreign.key))}
    if kind == "plain TCP":
        return "tcp/" + endpoint.removeprefix("tls/"), {}
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["no certificate", "another CA", "another CA's certificate", "plain TCP"])
def test_a_client_without_a_bus_certificate_exchanges_nothing(secure, pki, kind):
    endpoint, router, ids = secure
    bad_ep, kwargs = _bad_credentials(kind, endpoint, ids, pki[1])
    # 1. A client (exit on failure, the default) does not even open.
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(bus.zenoh_config(mode="client", connect=[bad_ep], **kwargs))

    # 2. A peer that keeps trying opens, but not one message of its reaches the router's subscriber,
    #    which a certified actor reaches on the same key first.
    key = K.transitions("0")
    with subscribed(router, K.transitions_all) as inbox, clients(endpoint, ids, "actor-0") as (actor,):
        bus.wait_for_subscriber(actor, key, timeout_s=5.0)
        actor.put(key, b"legit", congestion_control=BLOCK)
        inbox.expect(key, b"legit")
        overrides = {**kwargs.pop("overrides", {}), "connect/exit_on_failure": False}
        with zenoh.open(bus.zenoh_config(mode="peer", connect=[bad_ep], overrides=overrides, **kwargs)) as bad:
            deadline = time.monotonic() + QUIET_S
            while time.monotonic() < deadline:
                bad.put(key, b"forged", congestion_control=zenoh.CongestionControl.DROP)
                time.sleep(0.05)
            assert list(bad.info.routers_zid()) == [] and list(bad.info.peers_zid()) == []
        assert quiet(inbox, seconds=0.2) == []


def test_a_certified_client_connects_by_ip_and_by_name(secure):
    endpoint, router, ids = secure
    for ep in (endpoint, endpoint.replace("127.0.0.1", "localhost")):
        with clients(ep, ids, "operator") as (op,):
            assert list(op.info.routers_zid()) == [router.zid()]


@pytest.mark.parametrize("impostor", ["actor-0", "operator"])
def test_a_router_with_another_identitys_certificate_is_refused_by_clients(pki, impostor):
    """A key that is not the router's cannot pose as the router: the TLS handshake fails (its certificate has
    no server usage and names no host), so no client of the run ever opens a session to it."""
    ids, _ = pki
    endpoint = bus.free_tls_endpoint()
    with bus.open_session(mode="router", listen=[endpoint], tls=ids[impostor].tls) as fake:
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(bus.zenoh_config(mode="client", connect=[endpoint], tls=ids["learner"].tls))
        assert list(fake.info.peers_zid()) == [] and list(fake.info.routers_zid()) == []
    # the real router's certificate, on a fresh port: the same client gets in
    endpoint, real = _router(ids, bus.acl_config(RUN, ACTORS))
    try:
        with clients(endpoint, ids, "learner") as (learner,):
            assert list(learner.info.routers_zid()) == [real.zid()]
    finally:
        real.close()


# -------------------------------------------------------------------------------------------- who puts


def _legit_paths(replay, learner, operator, actor1, a1_inbox, replay_inbox) -> None:
    """A message of the rightful publisher arrives on every path the forgeries will take."""
    for session, key, inbox in ((actor1, K.transitions("1"), replay_inbox), (learner, K.weights, a1_inbox),
                                (operator, K.control, a1_inbox), (replay, K.flow, a1_inbox)):
        bus.wait_for_subscriber(session, key, timeout_s=5.0)
        session.put(key, b"legit", congestion_control=BLOCK)
        inbox.expect(key, b"legit")


FORGED_KEYS = [K.weights, K.control, K.flow, K.transitions("1"), K.stats("learner", "0"), K.replay_sample]


def test_an_actor_puts_its_own_transitions_and_nothing_else(secure):
    endpoint, router, ids = secure
    names = ("replay", "learner", "operator", "actor-1", "actor-0")
    with clients(endpoint, ids, *names) as (replay, learner, operator, actor1, actor0), \
            subscribed(router, f"{K.prefix}/**") as everything, \
            subscribed(replay, K.transitions_all) as replay_in, \
            subscribed(actor1, K.weights) as a1_weights, subscribed(actor1, K.control) as a1_control, \
            subscribed(actor1, K.flow) as a1_flow:
        _legit_paths(replay, learner, operator, actor1, _Any(a1_weights, a1_control, a1_flow), replay_in)

        own = K.transitions("0")
        bus.wait_for_subscriber(actor0, own, timeout_s=5.0)
        actor0.put(own, b"mine", congestion_control=BLOCK)
        replay_in.expect(own, b"mine")
        for key in FORGED_KEYS:
            actor0.put(key, b"forged " + key.encode(), congestion_control=BLOCK)
        actor0.put(own, b"fence", congestion_control=BLOCK)  # ordered after the forgeries
        replay_in.expect(own, b"fence")
        everything.expect(own, b"fence")
        assert quiet(everything, replay_in, a1_weights, a1_control, a1_flow) == []


class _Any:
    """Expect on whichever of several inboxes holds the key's messages."""

    def __init__(self, *inboxes: Inbox) -> None:
        self.inboxes = inboxes

    def expect(self, key: str, payload: bytes, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any((key, payload) in box.items for box in self.inboxes):
                return
            for box in self.inboxes:
                box.wait(lambda items: (key, payload) in items, 0.05)
        raise AssertionError(f"{key} {payload!r} not delivered within {timeout_s} s")


def test_forged_puts_stop_at_the_router_even_when_sent(leaky):
    """actor-0 knows of every subscriber here, so its session does send each forgery: the router drops them."""
    endpoint, router, ids = leaky
    with clients(endpoint, ids, "actor-0") as (actor0,), subscribed(router, f"{K.prefix}/**") as everything:
        for key in FORGED_KEYS:
            with actor0.declare_publisher(key) as pub:
                bus.wait_matched(pub, key, timeout_s=5.0)  # it has a reader it knows of: the put is sent
        own = K.transitions("0")
        actor0.put(own, b"mine", congestion_control=BLOCK)
        everything.expect(own, b"mine")
        for key in FORGED_KEYS:
            actor0.put(key, b"forged " + key.encode(), congestion_control=BLOCK)
        actor0.put(own, b"fence", congestion_control=BLOCK)
        everything.expect(own, b"fence")
        assert quiet(everything) == []


def test_only_the_operator_sends_control_and_every_service_hears_it(secure):
    endpoint, router, ids = secure
    with clients(endpoint, ids, "replay", "learner", "actor-0", "operator") as (replay, learner, actor0, op):
        with subscribed(replay, K.control) as r, subscribed(learner, K.control) as lr, \
                subscribed(actor0, K.control) as a:
            bus.wait_for_subscriber(op, K.control, timeout_s=5.0)
            stop = P.encode_control("shutdown")
            op.put(K.control, stop, congestion_control=BLOCK)
            for inbox in (r, lr, a):
                inbox.expect(K.control, stop)
                assert P.decode_control(inbox.items[0][1]) == "shutdown"
            # services hear control; they do not send it. (A session's own subscriber hears its own
            # put locally, without the router: only the other sessions' inboxes count.)
            replay.put(K.control, b"forged by replay", congestion_control=BLOCK)
            learner.put(K.control, b"forged by learner", congestion_control=BLOCK)
            time.sleep(QUIET_S)
            assert [p for _, p in lr.forged() + a.forged()].count(b"forged by replay") == 0
            assert [p for _, p in r.forged() + a.forged()].count(b"forged by learner") == 0
            assert r.forged() == [(K.control, b"forged by replay")]  # the put did happen


# ------------------------------------------------------------------------------------------ queries


def test_the_learner_serves_weights_and_actors_fetch_them(secure):
    endpoint, router, ids = secure

    def serve(session, key, payload):
        def on_query(query) -> None:
            with query:
                query.reply(key, payload)
        return session.declare_queryable(key, on_query)

    with clients(endpoint, ids, "learner", "replay", "actor-0") as (learner, replay, actor0):
        q_weights = serve(learner, K.weights, b"weights v7")
        q_forged = serve(replay, K.weights, b"forged weights")  # the replay may not serve weights
        q_sample = serve(replay, K.replay_sample, b"batch")
        try:
            bus.wait_for_queryable(actor0, K.weights, timeout_s=5.0)
            replies = list(actor0.get(K.weights, timeout=2.0))
            assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"weights v7"]

            bus.wait_for_queryable(learner, K.replay_sample, timeout_s=5.0)
            assert [r.ok.payload.to_bytes() for r in learner.get(K.replay_sample, timeout=2.0) if r.ok] == [b"batch"]
            # an actor may not draw samples: its query stops at the router, nothing answers
            t0 = time.monotonic()
            assert [r for r in actor0.get(K.replay_sample, timeout=QUIET_S) if r.ok] == []
            assert time.monotonic() - t0 < QUIET_S + 1.0
        finally:
            for q in (q_weights, q_forged, q_sample):
                q.undeclare()


# --------------------------------------------------------------------------------- liveliness, stats


def test_tokens_and_stats_reach_the_supervisor_and_operator_under_own_names_only(secure):
    endpoint, router, ids = secure
    seen_router, seen_op = Inbox(), Inbox()
    r_sub = router.liveliness().declare_subscriber(K.alive_all, seen_router, history=True)
    try:
        with clients(endpoint, ids, "operator", "learner", "actor-0") as (op, learner, actor0), \
                subscribed(router, K.stats_all) as r_stats, subscribed(op, K.stats_all) as op_stats, \
                subscribed(learner, K.stats("actor", "*")) as l_stats:
            o_sub = op.liveliness().declare_subscriber(K.alive_all, seen_op, history=True)
            forged_tokens = [actor0.liveliness().declare_token(k) for k in (K.alive("actor", "1"),
                                                                            K.alive("learner", "0"))]
            token = actor0.liveliness().declare_token(K.alive("actor", "0"))
            for inbox in (seen_router, seen_op):
                inbox.expect(K.alive("actor", "0"), b"")
            assert bus.wait_for_liveliness(op, K.alive("actor", "*"), timeout_s=2.0) == K.alive("actor", "0")

            mine = K.stats("actor", "0")
            bus.wait_for_subscriber(actor0, mine, timeout_s=5.0)
            actor0.put(mine, b"stats", congestion_control=BLOCK)
            for inbox in (r_stats, op_stats, l_stats):
                inbox.expect(mine, b"stats")
            for key in (K.stats("actor", "1"), K.stats("learner", "0"), K.stats("supervisor", "0")):
                actor0.put(key, b"forged", congestion_control=BLOCK)
            actor0.put(mine, b"fence", congestion_control=BLOCK)
            r_stats.expect(mine, b"fence")
            time.sleep(QUIET_S)
            assert [k for k, _ in seen_router.items] == [K.alive("actor", "0")]
            assert [k for k, _ in seen_op.items] == [K.alive("actor", "0")]
            assert quiet(r_stats, op_stats, l_stats, seconds=0) == []
            for t in (token, *forged_tokens):
                t.undeclare()
            o_sub.undeclare()
    finally:
        r_sub.undeclare()


# ------------------------------------------------------------------------------------- message size


@pytest.fixture
def small_router(pki):
    ids, _ = pki
    endpoint, router = _router(ids, bus.acl_config(RUN, ACTORS), max_message_size=256 << 10)
    yield endpoint, router, ids
    router.close()


def test_an_oversized_message_is_dropped_and_the_link_stays_up(small_router):
    endpoint, router, ids = small_router
    key = K.transitions("0")
    with clients(endpoint, ids, "actor-0") as (actor0,), subscribed(router, K.transitions_all) as inbox:
        bus.wait_for_subscriber(actor0, key, timeout_s=5.0)
        actor0.put(key, b"small", congestion_control=BLOCK)  # one batch, not fragmented
        inbox.expect(key, b"small")
        actor0.put(key, b"forged" + b"b" * (512 << 10), congestion_control=BLOCK)
        actor0.put(key, b"fence", congestion_control=BLOCK)  # arrives after the big one would have
        inbox.expect(key, b"fence")
        assert [p for _, p in inbox.items] == [b"small", b"fence"]


@pytest.mark.xfail(reason="Zenoh 1.10: once a link has reassembled one fragmented message (> 64 KiB), "
                          "rx/max_message_size no longer drops oversized ones", strict=False)
def test_an_oversized_message_after_a_large_one_is_dropped(small_router):
    endpoint, router, ids = small_router
    key = K.transitions("0")
    with clients(endpoint, ids, "actor-0") as (actor0,), subscribed(router, K.transitions_all) as inbox:
        bus.wait_for_subscriber(actor0, key, timeout_s=5.0)
        fragmented = b"f" * (100 << 10)  # over one 64 KiB batch, under the 256 KiB bound
        actor0.put(key, fragmented, congestion_control=BLOCK)
        inbox.expect(key, fragmented)
        actor0.put(key, b"forged" + b"b" * (512 << 10), congestion_control=BLOCK)
        actor0.put(key, b"fence", congestion_control=BLOCK)
        inbox.expect(key, b"fence")
        assert inbox.forged() == []
