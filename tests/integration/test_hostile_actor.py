"""A hostile or buggy actor against real replay, learner and actor processes on 127.0.0.1 (issue items 2, 3, 5).

The test's own router session plays the attacker: it puts crafted transitions messages (stream numbers at the
int64 edge, hundreds of actor ids, floods, out-of-range rewards) and floods `weights` queries. The services must
keep their pids, count each refusal in their stats, and honest actors must keep stepping.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import zenoh

from common.agent.spec import OBS_DIM
from common.wire import protocol
from tests.batches import make_batch
from tests.integration.conftest import StatsWatch, config_over

BLOCK = zenoh.CongestionControl.BLOCK
FAST = {"agent": {"error_buffer": 1e9, "min_size_to_sample": 64}, "replay": {"commit_interval_s": 0.3},
        "actor": {"publish_batch": 16, "publish_interval_s": 0.1}}


def _config(tmp_path, endpoint, run, **sections):
    return config_over(FAST, tmp_path, endpoint, run, **sections)


def _raw(actor: str, batch, stream) -> bytes:
    """A transitions message with any stream numbers, as a hostile actor builds it (no encoder checks)."""
    body = {"actor": actor, "fields": protocol._batch_to_wire(batch), "stream": list(stream),
            "v": protocol.SCHEMA_VERSION, "kind": "transitions"}
    return msgpack.packb(body, use_bin_type=True)


def _flows(router, keys):
    got: list[protocol.Flow] = []
    router.declare_subscriber(keys.flow, lambda s: got.append(protocol.decode_flow_state(s.payload.to_bytes())))
    return got


# --------------------------------------------------------------------------------- 2: stream numbers


def test_stream_numbers_at_the_int64_edge_neither_kill_the_replay_nor_stall_the_actors(tmp_path, endpoint, router,
                                                                                      services):
    config = _config(tmp_path, endpoint, "edge")
    keys = protocol.Keys("edge")
    watch = StatsWatch(router, "edge")
    replay = services.start("replay", config, endpoint)
    actor = services.start("actor", config, endpoint, "0")
    watch.wait(lambda w: w.get("actor")["published"] > 0 and w.get("replay")["size"] > 0, 120, "an honest actor")
    pid = watch.get("replay")["pid"]
    edge = 2**63 - 1
    for i, stream in enumerate([(7, edge, 0), (9, edge - 10, edge - 10), (2**63 - 5, 0, 0)]):
        router.put(keys.transitions(f"evil{i}"), _raw(f"evil{i}", make_batch(16, i), stream), congestion_control=BLOCK)
    watch.wait(lambda w: w.get("replay")["rejected"] >= 3, 30, "the three poisoned messages refused")
    flows = _flows(router, keys)
    before = watch.get("actor")["published"]
    # the honest actor goes on publishing far past its resend buffer's worth of time, and reads every flow message
    watch.wait(lambda w: w.get("actor")["published"] > before + 200 and w.get("replay")["not_durable"] < 200, 60,
               "the honest actor to keep stepping")
    assert replay.poll() is None and watch.get("replay")["pid"] == pid
    assert watch.get("actor")["rejected"] == 0  # no flow message was refused
    assert flows and all(not a.startswith("evil") for f in flows for a in f.actors)
    assert services.stop(actor) == 0 and services.stop(replay) == 0
    # and nothing poisoned is in the log or snapshot: a resumed replay starts and serves
    replay = services.start("replay", config, endpoint, resume=True)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid, 60, "the resumed replay")
    assert watch.get("replay")["bad_log_frames"] == 0
    assert services.stop(replay) == 0


# --------------------------------------------------------------------------------- 3: many actor ids


def test_hundreds_of_actor_ids_neither_kill_the_replay_nor_lose_an_actors_marks(tmp_path, endpoint, router, services):
    config = _config(tmp_path, endpoint, "many", replay={"actor_expiry_s": 2.0})
    keys = protocol.Keys("many")
    watch = StatsWatch(router, "many")
    replay = services.start("replay", config, endpoint)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid, 60, "replay up")
    flows = _flows(router, keys)
    n_ids = 400  # the compose stack's hostname-hashed ids: every redeploy adds some
    for i in range(n_ids):
        stream = protocol.Stream(1000 + i, 0, 0)
        router.put(keys.transitions(f"h{i}"), protocol.encode_transitions(f"h{i}", make_batch(4, i), stream),
                   congestion_control=BLOCK)
    watch.wait(lambda w: w.get("replay")["total_inserted"] == 4 * n_ids, 60, "every id's rows stored")
    # every actor id's durable mark reaches the actors (paged over several flow messages)
    watch.wait(lambda w: len({a for f in flows for a, m in f.actors.items() if m.durable == 4}) == n_ids, 30,
               "durable marks of every actor id")
    assert replay.poll() is None
    # the ids are silent from here on: after actor_expiry_s they no longer go out in flow messages
    watch.wait(lambda w: w.get("replay")["actors_expired"] >= n_ids, 30, "silent ids expired")
    flows.clear()
    watch.wait(lambda w: len(flows) >= 3, 10, "fresh flow messages")
    assert all(not f.actors for f in flows[-2:])
    assert services.stop(replay) == 0
    # the snapshot does not carry them back, and a restart is fine
    replay = services.start("replay", config, endpoint, resume=True)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid and w.get("replay")["size"] == 4 * n_ids, 60,
               "the resumed replay")
    assert services.stop(replay) == 0


# --------------------------------------------------------------------------------- 5: quotas, rates, bounds


def test_a_flooding_actor_is_held_to_its_quota_and_rate_and_cannot_evict_honest_rows(tmp_path, endpoint, router,
                                                                                     services):
    config = _config(tmp_path, endpoint, "flood", agent={"capacity": 2000},
                     replay={"max_rows_per_s_per_actor": 500.0, "max_share_per_actor": 0.3})
    keys = protocol.Keys("flood")
    watch = StatsWatch(router, "flood")
    replay = services.start("replay", config, endpoint)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid, 60, "replay up")
    honest = make_batch(64, 1, policy_version=1)
    for k in range(10):  # 640 honest rows from one actor
        router.put(keys.transitions("good"), protocol.encode_transitions("good", honest, protocol.Stream(1, 64 * k, 0)),
                   congestion_control=BLOCK)
    watch.wait(lambda w: w.get("replay")["total_inserted"] == 640, 30, "the honest rows")
    # a numbered flood as fast as the bus takes it: 25 600 rows, 13x the buffer
    for k, evil in enumerate([make_batch(64, 2, policy_version=2)] * 400):
        router.put(keys.transitions("evil"), protocol.encode_transitions("evil", evil, protocol.Stream(2, 64 * k, 0)),
                   congestion_control=BLOCK)
    # and an unnumbered one (no stream: every message stands alone), paced just under the rate limit
    evil2 = make_batch(64, 3, policy_version=3)
    for _ in range(40):
        router.put(keys.transitions("evil2"), protocol.encode_transitions("evil2", evil2), congestion_control=BLOCK)
        time.sleep(0.1)  # (pacing the attacker, not waiting for the replay)
    watch.wait(lambda w: w.get("replay")["rejected_rate"] > 0 and w.get("replay")["rejected_quota"] > 0, 30,
               "the floods refused by rate and by quota")
    st = watch.get("replay")
    assert replay.poll() is None
    assert st["total_inserted"] < 640 + 2 * 1000 + 40 * 64 // 2  # far from the 28 800 rows sent
    reply = protocol.decode_sample_reply(list(router.get(keys.replay_sample, payload=protocol.encode_sample_request(
        4096, 1), timeout=5.0))[0].ok.payload.to_bytes(), OBS_DIM, protocol.ACT_DIM)
    assert reply.batch is not None
    shares = {v: float(np.mean(reply.batch.policy_version == v)) for v in (1, 2, 3)}
    assert shares[1] > 0.1, f"honest rows are {shares[1]:.0%} of the buffer"  # before: 0 (all evicted)
    assert shares[3] < 0.3 + 0.05, shares  # the paced flooder holds at most its quota of the full buffer
    assert services.stop(replay) == 0


def test_rewards_beyond_the_envs_bound_are_refused_and_counted(tmp_path, endpoint, router, services):
    from common.config import load_config

    config = _config(tmp_path, endpoint, "bounds")
    cfg = load_config(config)
    bound = protocol.reward_bound(cfg.env, cfg.agent.n_step)
    assert 100 < bound < 1e4  # the env's terms times n_step: two orders below the protocol's 1e4
    keys = protocol.Keys("bounds")
    watch = StatsWatch(router, "bounds")
    replay = services.start("replay", config, endpoint)
    watch.wait(lambda w: w.get("replay")["pid"] == replay.pid, 60, "replay up")
    bad = make_batch(16, 3)
    bad.reward[:] = 9e3  # in the protocol's range, far outside the env's
    router.put(keys.transitions("p"), protocol.encode_transitions("p", bad, protocol.Stream(1, 0, 0)),
               congestion_control=BLOCK)
    good = make_batch(16, 4)
    router.put(keys.transitions("p"), protocol.encode_transitions("p", good, protocol.Stream(1, 0, 0)),
               congestion_control=BLOCK)
    watch.wait(lambda w: w.get("replay")["rejected_bounds"] == 1 and w.get("replay")["total_inserted"] == 16, 30,
               "the poisoned batch refused, the good one stored")
    assert services.stop(replay) == 0


def test_a_weights_query_flood_is_rate_limited_at_the_learner(tmp_path, endpoint, router, services):
    config = _config(tmp_path, endpoint, "wq", learner={"weights_queries_per_s": 2.0})
    keys = protocol.Keys("wq")
    watch = StatsWatch(router, "wq")
    services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    watch.wait(lambda w: w.get("learner")["pid"] == learner.pid, 60, "learner up")
    answered = 0
    for _ in range(60):
        for r in router.get(keys.weights, timeout=2.0):
            answered += r.ok is not None
    watch.wait(lambda w: w.get("learner")["weights_queries_refused"] >= 40, 30, "the flood refused")
    assert 1 <= answered <= 20, answered  # the first ones are answered (late joiners get weights)
    assert learner.poll() is None
    assert services.stop(learner) == 0
