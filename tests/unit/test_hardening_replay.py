"""Hardening of the replay and learner (issue items 1, 2, 3, 5, 12b, 13): an in-process ReplayServer on a real
Zenoh session (a router of the test's own on 127.0.0.1), faults injected into its log and lock."""

from __future__ import annotations

import os
import stat
import threading

import pytest

from common.agent.spec import OBS_DIM
from common.config import load_config
from common.service import ServiceShell
from common.wire import bus
from common.wire import protocol as P
from services.replay.log import read_segments
from tests.batches import make_batch
from tests.integration.conftest import write_config


@pytest.fixture
def endpoint() -> str:
    return bus.free_tcp_endpoint()


@pytest.fixture
def router(endpoint):
    with bus.open_session(mode="router", listen=[endpoint]) as session:
        yield session


def _server(tmp_path, endpoint, resume=False, **sections):
    from services.replay.server import ReplayServer

    cfg = load_config(write_config(tmp_path, endpoint, run="hr", **sections))
    shell = ServiceShell("replay", "0", cfg, [endpoint], install_signals=False)
    ag, rc = cfg.agent, cfg.replay
    server = ReplayServer(shell, capacity=ag.capacity, samples_per_insert=ag.samples_per_insert,
                          min_size_to_sample=ag.min_size_to_sample, error_buffer=ag.error_buffer,
                          max_sample_batch=rc.max_sample_batch, snapshot_file=cfg.paths.snapshot,
                          snapshot_interval_s=0, seed=0, resume=resume, log_enabled=True,
                          commit_interval_s=rc.commit_interval_s, obs_dim=cfg.obs_dim,
                          **_extra(cfg))
    return server, shell, cfg


def _extra(cfg) -> dict:
    """The hardening settings, when the server takes them."""
    import inspect

    from services.replay.server import ReplayServer

    return {"config": cfg} if "config" in inspect.signature(ReplayServer).parameters else {}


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
            assert server._store(m, payload) == 10  # rows 0..9 reach the log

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
