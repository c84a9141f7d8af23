"""Hardening of the replay and learner (issue items 1, 2, 3, 5, 12b, 13): an in-process ReplayServer on a real
Zenoh session (a router of the test's own on 127.0.0.1), faults injected into its log and lock."""

from __future__ import annotations

import os
import stat
import threading

import numpy as np
import pytest

from common.agent.spec import OBS_DIM
from common.config import load_config
from common.service import ServiceShell
from common.wire import protocol as P
from services.replay.log import read_segments
from tests.batches import make_batch
from tests.integration.conftest import write_config


def _server(tmp_path, endpoint, resume=False, **sections):
    from services.replay.server import _make_server

    cfg = load_config(write_config(tmp_path, endpoint, run="hr", **sections))
    shell = ServiceShell("replay", "0", cfg, [endpoint], install_signals=False)
    try:
        return _make_server(shell, cfg, resume), shell, cfg
    except BaseException:
        shell.close()
        raise


def _message(actor: str, n: int, first: int, inc: int = 7, seed: int = 0):
    payload = P.encode_transitions(actor, make_batch(n, seed), P.Stream(inc, first, 0))
    return P.decode_transition_message(payload, OBS_DIM, P.ACT_DIM), payload


def _logged_rows(folder) -> int:
    return sum(len(P.decode_transition_message(p, OBS_DIM, P.ACT_DIM).batch) for p in read_segments(folder, 0))


class _HookLock:
    """The server's lock, running `hook` (once) just before the next acquire: a Zenoh thread slipping in."""

    def __init__(self):
        self._lock = threading.Lock()
        self.hook = None

    def __enter__(self):
        hook, self.hook = self.hook, None
        if hook is not None:
            hook()
        return self._lock.__enter__()

    def __exit__(self, *exc):
        return self._lock.__exit__(*exc)


# ------------------------------------------------------------------------------ 1: durable = logged


def test_rows_a_failed_append_kept_out_of_the_log_are_never_called_durable(tmp_path, endpoint, router):
    server, shell, cfg = _server(tmp_path, endpoint)
    try:
        server.lock = lock = _HookLock()
        m, payload = _message("a", 10, 0)
        with lock:
            assert server._store(m, payload) == 10
            server.log.sync(server.log.flush())  # rows 0..9 reach the log (written, fsync'ed)

        def fail(_payload):
            raise OSError(28, "No space left on device")

        def zenoh_thread_store():  # between commit's look at log_broken and its lock: a full disk
            server.log.append = fail
            m2, p2 = _message("a", 20, 10, seed=1)
            with lock:
                server._store(m2, p2)

        lock.hook = zenoh_thread_store
        server.commit()
        server.commit()
        st = server.tracker.actors["a"]
        in_log = _logged_rows(cfg.paths.snapshot.parent / "log")
        assert in_log == 10 and st.received == 30
        assert st.durable <= in_log, f"durable {st.durable} but only {in_log} rows in the log"
        assert server.stats()["not_durable"] >= 20
    finally:
        server.log.append = lambda p: None
        shell.close()


# ------------------------------------------------------------------------------ 2: stream bounds


@pytest.mark.parametrize("stream", [
    P.Stream(7, 2**63 - 1, 0),  # first row at the int64 edge: first + n overflows
    P.Stream(7, 2**62, 2**62),  # base and first far past any real stream
    P.Stream(2**62 + 1, 0, 0),  # incarnation past the bound (actors draw randbits(62) + 1)
])
def test_stream_numbers_beyond_the_bound_are_refused(stream):
    b = make_batch(3)
    with pytest.raises((P.ProtocolError, ValueError)):
        P.decode_transition_message(_raw_transitions("0", b, stream), OBS_DIM, P.ACT_DIM)
    with pytest.raises(ValueError):
        P.encode_transitions("0", b, stream)
    ok = P.Stream(P.MAX_INCARNATION, P.MAX_STREAM_ROW - 3, 0)
    assert P.decode_transition_message(P.encode_transitions("0", b, ok), OBS_DIM, P.ACT_DIM).stream == ok


def _raw_transitions(actor, batch, stream) -> bytes:
    """A transitions message with any stream numbers (what a hostile or buggy actor can send)."""
    import msgpack

    body = {"actor": actor, "fields": P._batch_to_wire(batch), "stream": list(stream), "v": P.SCHEMA_VERSION,
            "kind": "transitions"}
    return msgpack.packb(body, use_bin_type=True)


def test_encode_flow_range_checks_marks_and_stats_saturate():
    with pytest.raises(ValueError):
        P.encode_flow(True, 1, 1, {"0": P.ActorMark(1, 2**64, 0)})
    with pytest.raises(ValueError):
        P.encode_flow(True, 1, 1, {"0": P.ActorMark(1, -1, 0)})
    # a counter past int64 is saturated, not raised (a stats encoding error must never end a service)
    st = P.decode_stats(P.encode_stats("replay", "0", {"missing": 2**70, "lost": -(2**70)}))
    assert st.fields["missing"] == 2**63 - 1 and st.fields["lost"] == -(2**63)


def test_a_stats_or_flow_encoding_error_does_not_end_serve(tmp_path, endpoint, router):
    server, shell, cfg = _server(tmp_path, endpoint)
    try:
        calls = {"n": 0}

        def bad_stats():
            calls["n"] += 1
            if calls["n"] >= 3:
                shell.stop.set()
            raise ValueError("stats field 'missing': int out of int64 range")

        real_encode_flow = P.encode_flow

        def bad_flow(*a, **k):
            raise ValueError("actors: too many")

        server.stats = bad_stats
        P.encode_flow = bad_flow
        try:
            t = threading.Thread(target=server.serve)
            t.start()
            t.join(30)
        finally:
            P.encode_flow = real_encode_flow
        assert not t.is_alive()
        assert calls["n"] >= 3  # serve went on after the first failures
        assert server.encode_errors >= 3
    finally:
        shell.close()


# ------------------------------------------------------------------------------ 12b: config vs snapshot


def test_a_snapshot_of_another_obs_dim_or_capacity_is_refused_clearly_and_kept(tmp_path, endpoint, router):
    from common.persist import ConfigMismatchError

    server, shell, cfg = _server(tmp_path, endpoint, agent={"capacity": 5000})
    m, payload = _message("a", 10, 0)
    with server.lock:
        server._store(m, payload)
    server.snapshot()
    shell.close()
    snap = cfg.paths.snapshot
    assert snap.exists()
    with pytest.raises(ConfigMismatchError, match="capacity"):
        _server(tmp_path, endpoint, resume=True, agent={"capacity": 6000})
    assert snap.exists() and not list(snap.parent.glob("*.corrupt-*"))  # not set aside: it is not corrupt
    server, shell, _ = _server(tmp_path, endpoint, resume=True, agent={"capacity": 5000})
    try:
        assert server.buffer.size == 10
    finally:
        shell.close()


# ------------------------------------------------------------------------------ 13: power loss


def _fsync_recorder(monkeypatch):
    seen: list[tuple[int, bool]] = []
    real = os.fsync

    def rec(fd):
        st = os.fstat(fd)
        seen.append((st.st_ino, stat.S_ISDIR(st.st_mode)))
        return real(fd)

    monkeypatch.setattr(os, "fsync", rec)
    return seen


def test_a_new_log_segment_is_followed_by_an_fsync_of_the_log_folder(tmp_path, monkeypatch):
    from services.replay.log import ReplayLog

    seen = _fsync_recorder(monkeypatch)
    folder = tmp_path / "log"
    rl = ReplayLog(folder, fresh=True)
    ino = os.stat(folder).st_ino
    assert (ino, True) in seen, "the folder holding the first segment was not fsync'ed"
    seen.clear()
    rl.rotate()
    assert (ino, True) in seen, "the folder holding the rotated segment was not fsync'ed"
    rl.close()


def test_the_learner_version_file_is_fsynced_before_the_publish(tmp_path, monkeypatch):
    from services.learner.server import VersionFile

    seen = _fsync_recorder(monkeypatch)
    path = tmp_path / "learner" / "version"
    vf = VersionFile(path)
    assert (os.stat(path.parent).st_ino, True) in seen  # the new file's folder entry
    seen.clear()
    assert vf.record(5)
    assert (os.stat(path).st_ino, False) in seen, "version 5 recorded without an fsync"
    vf.close()
    assert VersionFile(path).highest == 5


# ------------------------------------------------------------------------------ 3: many actors


def test_flow_marks_of_many_actors_go_out_in_pages_each_actor_in_its_own():
    marks = {f"h{i}": P.ActorMark(i, 4, 4) for i in range(1000)}
    with pytest.raises(ValueError, match="at most"):
        P.encode_flow(True, 1, 1, marks)  # one message cannot hold them (the decoder's map bound)
    pages = P.paginate_marks(marks)
    assert len(pages) > 1 and all(len(p) <= P.MAX_FLOW_ACTORS for p in pages)
    got = {}
    for i, page in enumerate(pages):
        f = P.decode_flow_state(P.encode_flow(True, 1, 1, page, i, len(pages)))
        assert (f.page, f.pages) == (i, len(pages))
        assert all(P.flow_page(a, f.pages) == i for a in f.actors)
        got.update(f.actors)
    assert got == marks
    assert P.paginate_marks({}) == [{}] and P.decode_flow_state(P.encode_flow(True, 0, 1, {})).pages == 1


def test_the_number_of_actors_in_the_config_is_bounded(tmp_path):
    from common.config import ConfigError

    with pytest.raises(ConfigError, match="actors"):
        load_config(overrides={"actors": 5000})
    with pytest.raises(ConfigError, match="actors"):
        load_config(overrides={"actors": 20, "replay.max_actors": 10})
    assert load_config(overrides={"actors": 20, "replay.max_actors": 20}).actors == 20


def test_silent_actor_ids_expire_once_durable_and_new_ids_beyond_max_actors_are_refused(tmp_path, endpoint, router):
    import time

    server, shell, cfg = _server(tmp_path, endpoint, replay={"actor_expiry_s": 5.0, "max_actors": 3},
                                 **{"": {"actors": 1}})
    try:
        for a in ("a", "b", "c", "d"):
            m, payload = _message(a, 4, 0)
            with server.lock:
                if server._admit(a, m):
                    server._store(m, payload)
        assert set(server.tracker.actors) == {"a", "b", "c"} and server.rejected_quota == 1
        assert server.expire_actors(time.monotonic() + 10) == 0  # not durable yet: kept
        server.commit()
        assert server.expire_actors(time.monotonic() + 10) == 3 and not server.tracker.actors
        assert server.stats()["actors_expired"] == 3
        m, payload = _message("d", 4, 0)
        with server.lock:
            assert server._admit("d", m)
    finally:
        shell.close()


# ------------------------------------------------------------------------------ 5: bounds


def test_the_reward_bound_follows_the_envs_weights_and_n_step():
    from common.config import EnvConfig

    env = EnvConfig()  # progress 10, success 100, collision 50: 160 a step
    assert P.reward_bound(env, 1) == pytest.approx(160.0)
    assert P.reward_bound(env, 3) == pytest.approx(480.0)
    assert P.reward_bound(EnvConfig(gap_bonus=20.0, heading_penalty=1.0), 1) == pytest.approx(180 + np.pi)


def test_observations_beyond_the_envs_bound_are_refused_in_state_mode(tmp_path, endpoint, router):
    from common.sim.env import STATE_BOUND

    assert P.obs_bound(load_config(overrides={"env.obs_mode": "state"}).env) == STATE_BOUND
    assert P.obs_bound(load_config().env) == P.MAX_ABS_OBS  # VAE latents declare no range of their own
    server, shell, cfg = _server(tmp_path, endpoint, env={"obs_mode": "state"})
    try:
        good = make_batch(8, 0, obs_dim=cfg.obs_dim)
        bad = make_batch(8, 1, obs_dim=cfg.obs_dim)
        bad.next_obs[3, 2] = 50.0  # in the protocol's 1e4, beyond the env's clip at 10
        for i, b in enumerate((bad, good)):
            payload = P.encode_transitions("s", b, P.Stream(1, 0, 0))
            m = P.decode_transition_message(payload, cfg.obs_dim, P.ACT_DIM)
            with server.lock:
                assert server._admit("s", m) == (i == 1)
        assert server.stats()["rejected_bounds"] == 1
    finally:
        shell.close()


def test_privileged_states_beyond_the_envs_clip_are_refused_and_stored_ones_survive_a_snapshot(tmp_path, endpoint,
                                                                                              router):
    from common.agent.types import TransitionBatch

    server, shell, cfg = _server(tmp_path, endpoint, agent={"asymmetric": True, "capacity": 20000,
                                                            "min_size_to_sample": 128})
    try:
        assert server.state_dim == cfg.state_dim > 0 and server.buffer.state_dim == cfg.state_dim
        rng = np.random.default_rng(0)

        def rows(seed: int, big: bool = False) -> TransitionBatch:
            b = make_batch(8, seed, obs_dim=cfg.obs_dim)
            st = rng.uniform(-1, 1, (8, cfg.state_dim)).astype(np.float32)
            if big:
                st[5, 0] = 12.0  # in the protocol's 1e4, beyond the env's clip at STATE_BOUND (10)
            return TransitionBatch(**{**vars(b), "state": st, "next_state": st[::-1].copy()})

        for i, b in enumerate((rows(1, big=True), rows(2))):
            payload = P.encode_transitions("s", b, P.Stream(1, 0, 0))
            m = P.decode_transition_message(payload, cfg.obs_dim, P.ACT_DIM, state_dim=cfg.state_dim)
            with server.lock:
                assert server._admit("s", m) == (i == 1)
                if i == 1:
                    server._store(m, payload)
        assert server.stats()["rejected_bounds"] == 1 and server.buffer.size == 8
        kept = server.buffer.state()["next_state"].copy()
    finally:
        shell.close()
    from services.replay.server import load_snapshot, save_snapshot, snapshot_state

    arrays, meta = snapshot_state(server.buffer, server.limiter, {})
    save_snapshot(tmp_path / "snap.npz", arrays, meta)
    settings = dict(samples_per_insert=32.0, min_size_to_sample=128, error_buffer=64_000.0)
    buf, _, _ = load_snapshot(tmp_path / "snap.npz", settings, {"state_dim": cfg.state_dim})
    np.testing.assert_array_equal(buf.state()["next_state"], kept)
    with pytest.raises(Exception, match="state_dim"):  # a run without the state refuses this snapshot
        load_snapshot(tmp_path / "snap.npz", settings, {"state_dim": 0})
