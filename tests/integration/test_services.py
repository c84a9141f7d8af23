"""Actor -> replay -> learner -> actor over real Zenoh sessions and real processes on loopback."""

from __future__ import annotations

import time

import numpy as np
import zenoh

from common.agent.spec import OBS_DIM
from common.agent.types import ACT_DIM
from common.nets.policy import Actor, weight_shapes
from common.wire import protocol
from tests.integration.conftest import StatsWatch, write_config

HIDDEN = (400, 300)  # the default [agent] hidden layers, which these services run
BLOCK = zenoh.CongestionControl.BLOCK  # the flood must arrive, not be dropped on the sender's side


def _sample(session, keys, n: int, request_id: int = 1):
    replies = list(session.get(keys.replay_sample, payload=protocol.encode_sample_request(n, request_id), timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None
    return protocol.decode_sample_reply(replies[0].ok.payload.to_bytes(), OBS_DIM, ACT_DIM)


def test_pipeline_transitions_samples_weights(tmp_path, endpoint, router, services):
    config = write_config(tmp_path, endpoint)
    keys = protocol.Keys("it")
    watch = StatsWatch(router, "it")
    weights_seen: list[int] = []
    shapes = weight_shapes(Actor(OBS_DIM, ACT_DIM, HIDDEN))

    def on_weights(sample):
        version, tensors = protocol.decode_weights(sample.payload.to_bytes(), shapes)
        weights_seen.append(version)

    sub = router.declare_subscriber(keys.weights, on_weights)
    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    actor = services.start("actor", config, endpoint, sid="0")

    # Transitions flow actor -> replay.
    watch.wait(lambda w: w.get("replay")["size"] >= 128, 90, "replay to fill past min size")
    assert watch.get("actor")["env_steps"] > 0
    # The learner samples and publishes weights with increasing versions; the actor picks them up.
    watch.wait(lambda w: w.get("learner")["updates"] >= 20, 60, "learner updates")
    watch.wait(lambda w: w.get("actor")["policy_version"] > 0, 60, "actor to load learner weights")
    assert len(weights_seen) >= 2 and weights_seen == sorted(weights_seen) and weights_seen[-1] > 0
    # the replay's own stats come on their own clock: wait for them to show what the learner has sampled
    watch.wait(lambda w: w.get("replay")["total_sampled"] >= 64 * 20, 30, "the replay to count the samples")
    assert watch.get("replay")["samples_per_s"] > 0
    lag = watch.get("learner")
    assert lag["lag_max"] >= lag["lag_min"] and lag["lag_max"] > 0  # actors act on older weights than the newest

    # A sample query gets exactly the batch size it asks for, with valid contents.
    reply = _sample(router, keys, 64)
    assert reply.batch is not None and len(reply.batch) == 64
    assert np.isfinite(reply.batch.obs).all() and np.abs(reply.batch.action).max() <= 1.0
    late = []  # a late joiner gets the latest weights from the learner's queryable
    for r in router.get(keys.weights, timeout=5.0):
        if r.ok is not None:
            late.append(protocol.decode_weights(r.ok.payload.to_bytes(), shapes)[0])
    assert late and late[0] >= weights_seen[0]

    for p in (actor, learner, replay):
        assert services.stop(p) == 0
    assert (tmp_path / "runs/it/learner/checkpoint.pt").exists()
    assert (tmp_path / "runs/it/replay/replay.npz").exists()
    sub.undeclare()


def test_a_stopping_learner_never_repeats_a_version(tmp_path, endpoint, router, services):
    """Every update is broadcast (publish_every 1), so the final publish at shutdown must not repeat the last one."""
    config = write_config(tmp_path, endpoint, learner={"publish_every": 1, "checkpoint_interval_s": 0})
    keys = protocol.Keys("it")
    watch = StatsWatch(router, "it")
    seen: list[int] = []
    shapes = weight_shapes(Actor(OBS_DIM, ACT_DIM, HIDDEN))
    sub = router.declare_subscriber(keys.weights,
                                    lambda s: seen.append(protocol.decode_weights(s.payload.to_bytes(), shapes)[0]))
    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    actor = services.start("actor", config, endpoint, sid="0")
    watch.wait(lambda w: w.get("learner")["updates"] >= 5, 120, "learner updates")
    for p in (actor, replay, learner):  # the learner stops last, idle, right after its last broadcast
        assert services.stop(p) == 0
    time.sleep(1.0)  # the last broadcasts
    sub.undeclare()
    assert len(seen) >= 5
    assert all(b > a for a, b in zip(seen, seen[1:], strict=False)), seen


def _valid_batch(n: int, first_episode: int) -> protocol.TransitionBatch:
    rng = np.random.default_rng(first_episode)
    b = protocol.TransitionBatch.zeros(n, OBS_DIM)
    b.obs[:] = rng.uniform(-1, 1, b.obs.shape)
    b.next_obs[:] = b.obs + 0.5
    b.action[:] = rng.uniform(-1, 1, b.action.shape)
    b.reward[:] = np.arange(n)
    b.episode_id[:] = first_episode + np.arange(n)
    return b


def _bad_payloads(good: bytes) -> list[bytes]:
    rng = np.random.default_rng(0)
    bad = [b"", b"\x00", bytes(rng.integers(0, 256, 300, dtype=np.uint8)), good[: len(good) // 2], good[:-1]]
    for _ in range(30):  # bit flips of a real message
        flipped = bytearray(good)
        i = int(rng.integers(0, len(flipped)))
        flipped[i] ^= 1 << int(rng.integers(0, 8))
        bad.append(bytes(flipped))
    b = _valid_batch(8, 0)
    wrong_shape = protocol.TransitionBatch(
        **{**b.__dict__, "obs": np.zeros((8, 12), np.float32), "next_obs": np.zeros((8, 12), np.float32)})
    bad.append(protocol.encode_transitions("a0", wrong_shape))  # obs of 12, the run has 65
    import msgpack

    huge = msgpack.unpackb(good, raw=False)
    huge["fields"]["obs"]["shape"] = [10**12, OBS_DIM]
    bad.append(msgpack.packb(huge, use_bin_type=True))
    nan_msg = msgpack.unpackb(good, raw=False)
    arr = np.frombuffer(nan_msg["fields"]["reward"]["data"], np.float32).copy()
    arr[0] = np.nan
    nan_msg["fields"]["reward"]["data"] = arr.tobytes()
    bad.append(msgpack.packb(nan_msg, use_bin_type=True))
    dtype_msg = msgpack.unpackb(good, raw=False)
    dtype_msg["fields"]["obs"]["dtype"] = "<f8"
    bad.append(msgpack.packb(dtype_msg, use_bin_type=True))
    return bad


def test_bad_input_is_counted_and_dropped(tmp_path, endpoint, router, services):
    """Flood every key with junk: services keep running, counts go up, stored data is untouched."""
    config = write_config(tmp_path, endpoint, agent={"min_size_to_sample": 10, "error_buffer": 1e9})
    keys = protocol.Keys("it")
    watch = StatsWatch(router, "it")
    replay = services.start("replay", config, endpoint)
    learner = services.start("learner", config, endpoint)
    watch.wait(lambda w: bool(w.get("replay") and w.get("learner")), 60, "replay and learner up")

    good = _valid_batch(50, 1000)
    pub = router.declare_publisher(keys.transitions("a0"), congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(protocol.encode_transitions("a0", good))
    watch.wait(lambda w: w.get("replay")["total_inserted"] == 50, 20, "the good batch stored")

    bad = _bad_payloads(protocol.encode_transitions("a0", _valid_batch(16, 5)))
    sent = 0
    for _ in range(10):  # the flood: ~500 bad transition messages, plus junk on every other key
        for payload in bad:
            pub.put(payload)
            sent += 1
    # A message whose key and body disagree on the actor is bad too.
    router.put(keys.transitions("a1"), protocol.encode_transitions("a0", _valid_batch(4, 7)), congestion_control=BLOCK)
    sent += 1
    for key in (keys.weights, keys.control, keys.flow, keys.stats("actor", "9")):
        for payload in bad[:20]:
            router.put(key, payload, congestion_control=BLOCK)
    for payload in bad[:20]:
        replies = list(router.get(keys.replay_sample, payload=payload, timeout=5.0))
        assert replies and replies[0].ok is None  # an error reply, promptly
    watch.wait(lambda w: w.get("replay")["rejected"] >= sent + 20, 30, "replay to count every bad message")

    assert replay.poll() is None and learner.poll() is None
    stats = watch.get("replay")
    assert stats["total_inserted"] == 50 and stats["size"] == 50
    # The buffer holds exactly the good rows: sample a lot and check every row against the original.
    reply = _sample(router, keys, 2000)
    assert reply.batch is not None
    idx = reply.batch.episode_id - 1000
    assert idx.min() >= 0 and idx.max() < 50
    np.testing.assert_array_equal(reply.batch.obs, good.obs[idx])
    np.testing.assert_array_equal(reply.batch.reward, good.reward[idx])
    watch.wait(lambda w: w.get("learner")["rejected"] >= 20, 30, "learner to count bad actor stats")
    assert services.stop(learner) == 0 and services.stop(replay) == 0


def test_actor_survives_junk_on_weights_flow_and_control(tmp_path, endpoint, router, services):
    config = write_config(tmp_path, endpoint, run="it2")
    keys = protocol.Keys("it2")
    watch = StatsWatch(router, "it2")
    actor = services.start("actor", config, endpoint, sid="3")
    watch.wait(lambda w: w.get("actor", "3")["env_steps"] > 5, 90, "actor stepping")
    bad = _bad_payloads(protocol.encode_transitions("a0", _valid_batch(16, 5)))
    names = Actor(OBS_DIM, ACT_DIM, HIDDEN).state_dict()
    real_weights = protocol.encode_weights(7, {k: v.numpy() for k, v in names.items()})
    bad += [real_weights[: len(real_weights) // 2], real_weights[:-3]]
    wrong_shape = protocol.encode_weights(9, {k: np.zeros((3, 3), np.float32) for k in names})
    bad.append(wrong_shape)
    for key in (keys.weights, keys.flow, keys.control):
        for payload in bad:
            router.put(key, payload, congestion_control=BLOCK)
    n_bad = 3 * len(bad)
    watch.wait(lambda w: w.get("actor", "3")["rejected"] >= n_bad, 30, "actor to count every bad message")
    steps = watch.get("actor", "3")["env_steps"]
    watch.wait(lambda w: w.get("actor", "3")["env_steps"] > steps, 30, "actor still stepping")
    assert watch.get("actor", "3")["policy_version"] == 0  # no junk was taken for weights
    router.put(keys.weights, real_weights, congestion_control=BLOCK)  # and real weights still are
    watch.wait(lambda w: w.get("actor", "3")["policy_version"] == 7, 30, "actor to load real weights")
    assert services.stop(actor) == 0
