"""Wire contract: round trips, and every malformed payload ends as ProtocolError (never another type)."""

from __future__ import annotations

import math

import msgpack  # tests craft malformed payloads by hand
import numpy as np
import pytest

from common.agent.spec import OBS_DIM
from common.wire import protocol as P
from common.wire.protocol import ProtocolError, TransitionBatch
from tests import batches

OBS, ACT = OBS_DIM, P.ACT_DIM


def make_batch(n: int = 64, seed: int = 0, obs_dim: int = OBS, act_dim: int = ACT) -> TransitionBatch:
    return batches.make_batch(n, seed, obs_dim, act_dim)

def assert_batches_equal(a: TransitionBatch, b: TransitionBatch) -> None:
    for f in P.FIELD_NAMES:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == P.FIELD_DTYPES[f] == y.dtype, f
        np.testing.assert_array_equal(x, y, err_msg=f)


def raw(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)


def repack(msg: dict) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


# ---------------------------------------------------------------------------------------------- keys


def test_keys_format_and_parse():
    k = P.Keys("run-1")
    assert k.transitions("a0") == "mac/run-1/transitions/a0"
    assert k.transitions_all == "mac/run-1/transitions/*"
    assert k.weights == "mac/run-1/weights"
    assert k.replay_sample == "mac/run-1/replay/sample"
    assert k.stats("learner", "0") == "mac/run-1/stats/learner/0"
    assert k.stats_all == "mac/run-1/stats/**"
    assert k.alive("actor", "a_3") == "mac/run-1/alive/actor/a_3"
    assert k.alive_all == "mac/run-1/alive/**"
    assert k.control == "mac/run-1/control"
    assert k.flow == "mac/run-1/replay/flow"
    assert k.stats("actor", "*") == "mac/run-1/stats/actor/*"  # subscription to every actor
    assert k.alive("actor", "*") == "mac/run-1/alive/actor/*"
    assert k.service_and_id(k.stats("replay", "r0")) == ("replay", "r0")
    assert k.service_and_id(k.alive("actor", "7")) == ("actor", "7")
    assert k.actor_of(k.transitions("a9")) == "a9"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "run 1", "x$", "é", "a" * 65, 3])
def test_keys_reject_bad_names(bad):
    with pytest.raises(ValueError, match="A-Za-z0-9"):
        P.Keys(bad)
    with pytest.raises(ValueError):
        P.Keys("ok").transitions(bad)


@pytest.mark.parametrize(
    "key", ["mac/other/stats/a/b", "mac/r/stats/a", "mac/r/weights", "mac/r/stats/a/b/c", "mac/r/alive/*/x"]
)
def test_service_and_id_rejects_foreign_keys(key):
    with pytest.raises(ProtocolError):
        P.Keys("r").service_and_id(key)


# ----------------------------------------------------------------------------------------- round trips


def test_transitions_round_trip_and_views():
    batch = make_batch()
    payload = P.encode_transitions("a0", batch)
    actor, got = P.decode_transitions(payload, OBS, ACT)
    assert actor == "a0" and len(got) == 64
    assert_batches_equal(batch, got)
    assert not got.obs.flags.writeable  # a view on the payload
    _, copied = P.decode_transitions(payload, OBS, ACT, copy=True)
    assert copied.obs.flags.writeable


def test_encode_casts_to_wire_dtypes_and_checks_shapes():
    b = make_batch(3)
    changed = {"reward": b.reward.astype(np.float64), "obs": np.asfortranarray(b.obs)}
    b64 = TransitionBatch(**{**vars(b), **changed})
    _, got = P.decode_transitions(P.encode_transitions("a", b64), OBS, ACT)
    assert got.reward.dtype == np.float32
    np.testing.assert_array_equal(got.obs, b.obs)
    with pytest.raises(ValueError, match="next_obs"):
        P.encode_transitions("a", TransitionBatch(**{**vars(b), "next_obs": b.next_obs[:, :3]}))
    with pytest.raises(ValueError, match="reward"):
        P.encode_transitions("a", TransitionBatch(**{**vars(b), "reward": b.reward[:2]}))
    with pytest.raises(ValueError, match="finite"):
        P.encode_transitions("a", TransitionBatch(**{**vars(b), "reward": np.full(3, np.nan, np.float32)}))


def test_batch_helpers():
    a, b = make_batch(3, seed=1), make_batch(5, seed=2)
    c = TransitionBatch.concat([a, b])
    assert len(c) == 8
    assert_batches_equal(c.select(slice(3, None)), b)
    z = TransitionBatch.zeros(2, OBS_DIM)
    assert z.obs.shape == (2, OBS) and z.terminated.dtype == bool


def test_sample_request_and_reply_round_trip():
    assert P.decode_sample_request(P.encode_sample_request(64, 12)) == (64, 12)
    batch = make_batch(64, seed=3)
    reply = P.decode_sample_reply(P.encode_sample_reply(12, batch), OBS, ACT)
    assert reply.request_id == 12 and reply.reason == ""
    assert_batches_equal(batch, reply.batch)
    assert reply.batch.obs.flags.writeable  # the learner hands these to torch
    not_ready = P.decode_sample_reply(P.encode_sample_reply(13, None, "rate limited"), OBS, ACT)
    assert not_ready == (13, None, "rate limited")
    assert P.decode_sample_reply(P.encode_sample_reply(14, None), OBS, ACT).reason == "not ready"
    with pytest.raises(ProtocolError, match="n"):
        P.decode_sample_request(P.encode_sample_request(65, 1), max_n=64)
    with pytest.raises(ValueError):
        P.encode_sample_request(0, 1)


def test_weights_round_trip_and_expected_shapes():
    rng = np.random.default_rng(0)
    tensors = {"net.0.weight": rng.standard_normal((400, 65)).astype(np.float32), "net.0.bias": np.zeros(400)}
    expected = {"net.0.weight": (400, 65), "net.0.bias": (400,)}
    version, got = P.decode_weights(P.encode_weights(7, tensors), expected)
    assert version == 7 and set(got) == set(tensors)
    assert got["net.0.bias"].dtype == np.float32 and got["net.0.weight"].flags.writeable
    np.testing.assert_array_equal(got["net.0.weight"], tensors["net.0.weight"])
    with pytest.raises(ProtocolError, match="shape expected"):
        P.decode_weights(P.encode_weights(7, tensors), {**expected, "net.0.bias": (300,)})
    with pytest.raises(ProtocolError, match="missing"):
        P.decode_weights(P.encode_weights(7, tensors), {**expected, "net.2.weight": (5, 300)})
    with pytest.raises(ValueError, match="finite"):
        P.encode_weights(1, {"w": np.array([np.inf], np.float32)})


def test_stats_round_trip_and_validation():
    fields = {"rate": 12.5, "count": 3, "ok": True, "name": "x", "lag": [1, 2.0, None], "bad": math.nan}
    s = P.decode_stats(P.encode_stats("replay", "r0", fields))
    assert (s.service, s.id) == ("replay", "r0")
    assert s.fields == {**fields, "bad": None}
    assert P.decode_stats(P.encode_stats("a", "b", {"x": np.float32(2.5)})).fields == {"x": 2.5}
    with pytest.raises(ValueError, match="expected"):
        P.encode_stats("a", "b", {"nested": {"x": 1}})
    with pytest.raises(ValueError):
        P.encode_stats("a", "b", {"l": [[1]]})
    msg = raw(P.encode_stats("a", "b", {"x": 1}))
    for junk in ({"y": 1}, [[1]], [{"a": 1}], math.inf, b"bytes", list(range(P.MAX_STATS_LIST + 1))):
        with pytest.raises(ProtocolError):
            P.decode_stats(repack({**msg, "fields": {"x": junk}}))


def test_flow_round_trip():
    assert P.decode_flow(P.encode_flow(True, 123)) == (True, 123)
    assert P.decode_flow(P.encode_flow(False, 0)) == (False, 0)
    with pytest.raises(ValueError):
        P.encode_flow(1, 5)
    with pytest.raises(ProtocolError, match="insert_ok"):
        P.decode_flow(repack({**raw(P.encode_flow(True, 1)), "insert_ok": 1}))
    # the rows taken in ever: the budget the actors share; a flow without it reads its size
    assert P.decode_flow_state(P.encode_flow(True, 50, inserted=7000)).inserted == 7000
    assert P.decode_flow_state(P.encode_flow(True, 50)).inserted == 50
    assert P.decode_flow_state(repack({k: v for k, v in raw(P.encode_flow(True, 9)).items()
                                       if k != "inserted"})).inserted == 9
    with pytest.raises(ValueError, match="inserted"):
        P.encode_flow(True, 5, inserted=-1)
    with pytest.raises(ProtocolError, match="inserted"):
        P.decode_flow_state(repack({**raw(P.encode_flow(True, 1)), "inserted": "many"}))


def test_control_round_trip():
    assert P.decode_control(P.encode_control("shutdown")) == "shutdown"
    with pytest.raises(ValueError):
        P.encode_control("reboot")
    with pytest.raises(ProtocolError, match="command"):
        P.decode_control(repack({**raw(P.encode_control("shutdown")), "command": "reboot"}))


# -------------------------------------------------------------------------------------- hostile input


def _transitions_msg(n: int = 4) -> dict:
    return raw(P.encode_transitions("a0", make_batch(n)))


def _with_field(msg: dict, field: str, **changes) -> bytes:
    fields = {**msg["fields"], field: {**msg["fields"][field], **changes}}
    return repack({**msg, "fields": fields})


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda m: repack({**m, "v": P.SCHEMA_VERSION + 1}), "schema version"),
        (lambda m: _with_field(m, "n_steps", data=b"\x01\x00\x01\x01"), "n_steps"),
        (lambda m: _with_field(m, "n_steps", data=b"\x01\x40\x01\x01"), "n_steps"),
        (lambda m: repack({**m, "v": True}), "schema version"),
        (lambda m: repack({k: v for k, v in m.items() if k != "v"}), "schema version"),
        (lambda m: repack({**m, "kind": "weights"}), "kind"),
        (lambda m: repack({**m, "actor": "a/b"}), "actor"),
        (lambda m: repack([1, 2, 3]), "map"),
        (lambda m: _with_field(m, "obs", dtype="<f8"), "dtype"),
        (lambda m: _with_field(m, "terminated", dtype="<f4"), "dtype"),
        (lambda m: _with_field(m, "obs", dtype="|O"), "dtype"),
        (lambda m: _with_field(m, "obs", shape=[4, 64]), "shape"),
        (lambda m: _with_field(m, "obs", shape=[4, 65, 1]), "shape"),
        (lambda m: _with_field(m, "obs", shape=[-4, 65]), "shape"),
        (lambda m: _with_field(m, "obs", shape="4,65"), "shape"),
        (lambda m: _with_field(m, "reward", shape=[3]), "rows"),
        (lambda m: _with_field(m, "obs", shape=[10**12, 65]), "shape"),
        (lambda m: _with_field(m, "obs", shape=[2**63 - 1, 65]), "shape"),
        (lambda m: _with_field(m, "obs", data=b"\0" * 7), "bytes"),
        (lambda m: _with_field(m, "obs", data="text"), "bytes"),
        (lambda m: _with_field(m, "reward", data=np.array([1, np.nan, 0, 0], "<f4").tobytes()), "finite"),
        (lambda m: _with_field(m, "next_obs", data=np.full((4, 65), np.inf, "<f4").tobytes()), "finite"),
        (lambda m: _with_field(m, "truncated", data=b"\x00\x02\x00\x01"), "bool"),
        (lambda m: repack({**m, "fields": {**m["fields"], "extra": m["fields"]["obs"]}}), "fields"),
        (lambda m: repack({**m, "fields": {k: v for k, v in m["fields"].items() if k != "obs"}}), "fields"),
    ],
)
def test_crafted_bad_transitions_are_rejected(mutate, match):
    with pytest.raises(ProtocolError, match=match):
        P.decode_transitions(mutate(_transitions_msg()), OBS, ACT)


def test_batch_size_limit_is_enforced_before_allocation():
    payload = P.encode_transitions("a0", make_batch(10))
    with pytest.raises(ProtocolError, match="n <= 8"):
        P.decode_transitions(payload, OBS, ACT, max_batch=8)
    huge = raw(P.encode_weights(1, {"w": np.zeros(3, np.float32)}))
    huge["tensors"]["w"]["shape"] = [1 << 40]
    with pytest.raises(ProtocolError, match="at most"):
        P.decode_weights(repack(huge))


def test_wrong_run_dims_are_rejected():
    payload = P.encode_transitions("a0", make_batch(4, obs_dim=10, act_dim=2))
    with pytest.raises(ProtocolError, match="shape"):
        P.decode_transitions(payload, OBS, ACT)
    assert len(P.decode_transitions(payload, 10, 2)[1]) == 4


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", "text", None, 5, b"\x81\xa1v\x01" + b"x"])
def test_garbage_payloads(payload):
    with pytest.raises(ProtocolError):
        P.decode_transitions(payload, OBS, ACT)


def _decoder_cases():
    """(decoder, a payload it accepts) for every message kind."""
    weights = P.encode_weights(4, {"w": np.ones((3, 2), np.float32), "b": np.zeros(3, np.float32)})
    reply = lambda p: P.decode_sample_reply(p, OBS, ACT)  # noqa: E731
    return [
        (lambda p: P.decode_transitions(p, OBS, ACT), P.encode_transitions("a0", make_batch(3))),
        (P.decode_sample_request, P.encode_sample_request(64, 9)),
        (reply, P.encode_sample_reply(9, make_batch(2))),
        (reply, P.encode_sample_reply(9, None, "too few stored")),
        (lambda p: P.decode_weights(p, {"w": (3, 2), "b": (3,)}), weights),
        (P.decode_weights, weights),
        (P.decode_stats, P.encode_stats("replay", "r0", {"a": 1, "b": [1.5, "x"], "c": None})),
        (P.decode_control, P.encode_control("shutdown")),
        (P.decode_flow, P.encode_flow(True, 42)),
    ]


def _expect_clean(decode, payload: bytes) -> bool:
    """True when decoded, False when rejected with ProtocolError; any other exception fails the test."""
    try:
        decode(payload)
        return True
    except ProtocolError:
        return False


def test_fuzz_random_truncated_and_bit_flipped_messages():
    rng = np.random.default_rng(1234)
    cases = _decoder_cases()
    decoded = rejected = 0
    for i in range(600):  # random bytes
        blob = rng.bytes(int(rng.integers(0, 200)))
        rejected += not _expect_clean(cases[i % len(cases)][0], blob)
    for i, (decode, good) in enumerate(cases):
        assert _expect_clean(decode, good), f"case {i} rejects its own message"
        for cut in rng.integers(0, len(good), 150):  # truncations
            assert not _expect_clean(decode, good[:cut])
        for _ in range(400):  # bit flips, one to three bits
            buf = bytearray(good)
            for pos in rng.integers(0, len(buf) * 8, int(rng.integers(1, 4))):
                buf[pos // 8] ^= 1 << (pos % 8)
            ok = _expect_clean(decode, bytes(buf))
            decoded += ok
            rejected += not ok
    assert rejected > 1000 and decoded > 0  # both outcomes occur: the mutations do bite


def test_fuzz_structural_mutations():
    """Replace or drop random parts of real messages with junk values of every msgpack type."""
    rng = np.random.default_rng(99)
    junk = [None, True, -1, 2**63, 2**64 - 1, 1.5, math.nan, "s", b"b", [], [1, [2]], {}, {"dtype": "<f4"}]
    junk.append({1: 2})

    def paths(obj, prefix=()):
        if isinstance(obj, dict):
            for k, v in obj.items():
                yield prefix + (k,)
                yield from paths(v, prefix + (k,))

    rejected = 0
    for decode, good in _decoder_cases():
        all_paths = list(paths(raw(good)))
        for _ in range(400):
            msg = raw(good)
            path = all_paths[int(rng.integers(len(all_paths)))]
            parent = msg
            for k in path[:-1]:
                parent = parent[k]
            if rng.random() < 0.2:
                del parent[path[-1]]
            else:
                parent[path[-1]] = junk[int(rng.integers(len(junk)))]
            rejected += not _expect_clean(decode, repack(msg))
    assert rejected > 2000


def test_flipped_bit_inside_float_data_is_caught_by_crc():
    good = P.encode_transitions("a0", make_batch(8))
    msg = raw(good)
    data = bytearray(msg["fields"]["obs"]["data"])
    data[17] ^= 0x01  # still a finite float: only the checksum can tell
    msg["fields"]["obs"]["data"] = bytes(data)
    with pytest.raises(ProtocolError, match="CRC"):
        P.decode_transitions(repack(msg), OBS, ACT)


def test_msgpack_bomb_is_rejected_without_allocating_more_than_its_size():
    import tracemalloc

    import msgpack

    # 2 MB of msgpack: an array header that promises 500 000 items, then 500 000 one-byte ints
    bomb = msgpack.packb({"v": P.SCHEMA_VERSION, "kind": "transitions", "fields": list(range(100)) * 5000})
    assert len(bomb) > 500_000
    big = msgpack.packb([0] * 2_000_000)  # 2 MB of small ints, no map at all
    for payload in (bomb, big):
        tracemalloc.start()
        with pytest.raises(ProtocolError, match="msgpack"):
            P.decode_transitions(payload, OBS, ACT)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < 4 * len(payload), f"peak {peak} bytes for a {len(payload)}-byte payload"


@pytest.mark.parametrize(("field", "value"), [("reward", 3e38), ("action", 1.5), ("obs", -2e4), ("next_obs", 2e4)])
def test_values_outside_the_declared_ranges_are_rejected(field, value):
    b = make_batch(4)
    arr = getattr(b, field).copy()
    arr.flat[1] = value
    payload = P.encode_transitions("a0", TransitionBatch(**{**vars(b), field: arr}))  # well formed, CRC right
    with pytest.raises(ProtocolError, match=f"{field}: values must lie in"):
        P.decode_transitions(payload, OBS, ACT)


def test_float16_weights_are_half_the_bytes_and_come_back_as_float32_within_float16_precision():
    rng = np.random.default_rng(0)
    w = {"net.0.weight": rng.standard_normal((256, 75), dtype=np.float32), "net.0.bias": np.zeros(256, np.float32)}
    full, half = P.encode_weights(3, w), P.encode_weights(3, w, dtype="float16")
    assert len(half) < 0.55 * len(full)
    version, got = P.decode_weights(half, {k: v.shape for k, v in w.items()})
    assert version == 3 and all(v.dtype == np.float32 for v in got.values())
    np.testing.assert_allclose(got["net.0.weight"], w["net.0.weight"], rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="float16's range"):  # the learner sends such weights as float32
        P.encode_weights(4, {"w": np.full(3, 7e4, np.float32)}, dtype="float16")
    with pytest.raises(ValueError, match="dtype"):
        P.encode_weights(4, w, dtype="int8")
