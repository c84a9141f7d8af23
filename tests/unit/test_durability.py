"""Pure cores of durability: stream bookkeeping, the replay log's frames, durable two-generation files."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from common import persist
from common.agent.spec import OBS_DIM
from common.wire import protocol as P
from services.replay.log import BLOCK, ReplayLog, read_segments, segment_path, segments
from services.replay.streams import StreamTracker


def test_in_order_rows_are_stored_and_counted_once():
    t = StreamTracker()
    assert t.admit("0", P.Stream(7, 0, 0), 10) == slice(0, 10)
    assert t.admit("0", P.Stream(7, 10, 0), 5) == slice(0, 5)
    assert t.actors["0"].received == 15 and t.duplicates == 0 and t.lost == 0


def test_a_resend_is_trimmed_to_what_is_new_and_whole_duplicates_are_dropped():
    t = StreamTracker()
    t.admit("0", P.Stream(7, 0, 0), 10)
    assert t.admit("0", P.Stream(7, 0, 0), 10) is None  # all seen
    assert t.admit("0", P.Stream(7, 5, 0), 10) == slice(5, 10)  # rows 5..9 seen, 10..14 new
    assert t.duplicates == 15 and t.actors["0"].received == 15


def test_a_message_after_a_gap_waits_for_the_resend_and_is_not_lost():
    t = StreamTracker()
    t.admit("0", P.Stream(7, 0, 0), 10)
    assert t.admit("0", P.Stream(7, 20, 0), 10) is None  # rows 10..19 were dropped on the way
    assert t.out_of_order == 10 and t.missing == 20 and t.lost == 0
    assert t.admit("0", P.Stream(7, 10, 0), 10) == slice(0, 10)
    assert t.admit("0", P.Stream(7, 20, 0), 10) == slice(0, 10)
    assert t.missing == 0 and t.lost == 0


def test_rows_an_old_incarnation_never_delivered_are_lost_when_a_new_one_appears():
    t = StreamTracker()
    t.admit("0", P.Stream(7, 0, 0), 10)
    t.admit("0", P.Stream(7, 20, 0), 6)  # sent up to 26, received 10
    assert t.admit("0", P.Stream(8, 0, 0), 4) == slice(0, 4)
    assert t.lost == 16 and t.actors["0"].incarnation == 8 and t.actors["0"].received == 4


def test_an_actor_base_past_what_was_received_counts_the_gap_lost():
    t = StreamTracker()
    t.admit("0", P.Stream(7, 0, 0), 10)
    assert t.admit("0", P.Stream(7, 30, 25), 5) is None  # base 25: rows 10..24 are gone for good
    assert t.lost == 15 and t.actors["0"].received == 25
    assert t.admit("0", P.Stream(7, 25, 25), 5) == slice(0, 5)


def test_durable_marks_never_pass_what_was_received_and_the_state_round_trips():
    t = StreamTracker()
    t.admit("0", P.Stream(7, 0, 0), 10)
    marks = t.received_marks()
    t.admit("0", P.Stream(7, 10, 0), 10)
    t.make_durable(marks)
    assert t.marks()["0"] == P.ActorMark(7, 20, 10)
    u = StreamTracker.from_state(t.state())
    assert u.marks() == t.marks()


def test_log_frames_come_back_in_order_and_a_torn_tail_ends_the_segment(tmp_path):
    log = ReplayLog(tmp_path, fresh=True)
    for i in range(5):
        log.append(bytes([i]) * (100 + i))
    log.sync(log.flush())
    nxt = log.rotate()
    log.append(b"second segment")
    log.close()
    assert list(read_segments(tmp_path, 0)) == [bytes([i]) * (100 + i) for i in range(5)] + [b"second segment"]
    assert list(read_segments(tmp_path, nxt)) == [b"second segment"]
    first = segment_path(tmp_path, segments(tmp_path)[0])
    data = first.read_bytes()
    first.write_bytes(data[:-50])  # a kill in the middle of the last frame
    assert list(read_segments(tmp_path, 0)) == [bytes([i]) * (100 + i) for i in range(4)] + [b"second segment"]
    reopened = ReplayLog(tmp_path, fresh=False)
    assert reopened.segment == nxt + 1  # never appends after a torn frame
    reopened.close()
    ReplayLog(tmp_path, fresh=True).close()
    assert list(read_segments(tmp_path, 0)) == []


def test_atomic_write_keeps_the_previous_generation(tmp_path):
    path = tmp_path / "f.bin"
    persist.atomic_write(path, lambda p: p.write_bytes(b"one"))
    persist.atomic_write(path, lambda p: p.write_bytes(b"two"))
    assert path.read_bytes() == b"two" and persist.previous(path).read_bytes() == b"one"
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_corrupt_file_is_set_aside_and_the_previous_generation_used(tmp_path):
    path = tmp_path / "state.npy"
    persist.atomic_write(path, lambda p: np.save(open(p, "wb"), np.arange(3)))
    persist.atomic_write(path, lambda p: np.save(open(p, "wb"), np.arange(4)))
    path.write_bytes(path.read_bytes()[:20])  # truncated
    (tmp_path / ".state.npy.x1.tmp").write_bytes(b"left by a killed writer")
    value, used = persist.load_generations(path, np.load, "test state")
    assert used == persist.previous(path) and list(value) == [0, 1, 2]
    assert len(list(tmp_path.glob("state.npy.corrupt-*"))) == 1
    assert not (tmp_path / ".state.npy.x1.tmp").exists()


def test_with_no_loadable_generation_the_refusal_is_clear(tmp_path):
    path = tmp_path / "ckpt.pt"
    path.write_bytes(b"garbage")
    with pytest.raises(persist.CorruptFileError, match="moved aside"):
        persist.load_generations(path, np.load, "checkpoint")
    assert persist.load_generations(tmp_path / "none.pt", np.load) is None


def test_a_full_disk_is_counted_not_raised(tmp_path):
    p = persist.Persister()

    def fill(tmp):
        raise OSError(28, os.strerror(28))  # what a write on a full disk raises

    assert p.write(tmp_path / "x", fill) is False
    assert p.errors == 1 and "No space" in p.last_error
    assert not list(tmp_path.iterdir())  # the temporary file is gone


def test_stream_and_flow_marks_travel_and_bad_ones_are_refused():
    b = P.TransitionBatch.zeros(3, OBS_DIM)
    m = P.decode_transition_message(P.encode_transitions("0", b, P.Stream(5, 9, 3)), OBS_DIM, P.ACT_DIM)
    assert m.stream == P.Stream(5, 9, 3) and len(m.batch) == 3
    assert P.decode_transition_message(P.encode_transitions("0", b), OBS_DIM, P.ACT_DIM).stream is None
    with pytest.raises((P.ProtocolError, ValueError), match="base"):  # refused when encoding, and decoding
        P.decode_transition_message(P.encode_transitions("0", b, P.Stream(5, 2, 3)), OBS_DIM, P.ACT_DIM)
    f = P.decode_flow_state(P.encode_flow(True, 10, 77, {"0": P.ActorMark(5, 12, 9)}))
    assert f.epoch == 77 and f.actors == {"0": P.ActorMark(5, 12, 9)}


def _record(monkeypatch, events: list) -> None:
    real_pwrite, real_fsync = os.pwrite, os.fsync

    def pwrite(fd, data, offset):
        n = real_pwrite(fd, data, offset)
        events.append(("pwrite", offset, n))
        return n

    def fsync(fd):
        events.append(("fsync",))
        return real_fsync(fd)

    monkeypatch.setattr(os, "pwrite", pwrite)
    monkeypatch.setattr(os, "fsync", fsync)


def _direct_or_skip(folder) -> None:
    """Skip where the test folder's file system refuses O_DIRECT (tmpfs): there the buffered path runs."""
    probe = ReplayLog(folder, fresh=True)
    probe.close()
    if not probe.direct:
        pytest.skip(f"{folder} refuses O_DIRECT")


def test_appends_are_written_in_groups_and_a_commit_returns_once_they_are_written_and_fsynced(tmp_path, monkeypatch):
    events: list = []
    _record(monkeypatch, events)
    log = ReplayLog(tmp_path, fresh=True, buffer_bytes=1000, direct=False)
    frames = [bytes([i]) * 100 for i in range(23)]  # 108 bytes a frame: a group of 10 passes 1000
    for f in frames[:3]:
        log.append(f)
    assert segment_path(tmp_path, log.segment).stat().st_size == 0  # staged in memory, not written yet
    for f in frames[3:]:
        log.append(f)
    events.clear()
    log.sync(log.flush())
    assert log.writes == 3 and log.bytes_written == 23 * 108  # frames 0-9, 10-19 (size), 20-22 (commit)
    assert events[-1] == ("fsync",) and ("pwrite", 20 * 108, 3 * 108) in events[:-1]  # the commit's, then fsync
    assert list(read_segments(tmp_path, 0)) == frames
    log.close()


def test_direct_writes_are_whole_blocks_a_commit_pads_the_last_and_the_next_write_goes_on_from_it(
        tmp_path, monkeypatch, caplog):
    _direct_or_skip(tmp_path)
    events: list = []
    _record(monkeypatch, events)
    log = ReplayLog(tmp_path, fresh=True, buffer_bytes=5000)
    assert log.direct
    frames = [bytes([i % 251 + 1]) * (300 + 37 * i) for i in range(40)]
    seen = []
    for i, f in enumerate(frames):
        log.append(f)
        if i % 7 == 3:  # commits between appends: each pads its last block, the next write starts there
            log.sync(log.flush())
            seen = list(read_segments(tmp_path, 0))
            assert seen == frames[: i + 1]  # everything committed is there, the padding read as the end
    log.sync(log.flush())
    writes = [(off, n) for kind, *rest in events if kind == "pwrite" for off, n in [rest]]
    assert writes and all(off % BLOCK == 0 and n % BLOCK == 0 for off, n in writes)
    size = segment_path(tmp_path, log.segment).stat().st_size
    total = sum(8 + len(f) for f in frames)
    assert size % BLOCK == 0 and total <= size < total + BLOCK  # padded to the block
    assert log.bytes_written == total  # a block written again counts once
    with caplog.at_level("WARNING"):
        assert list(read_segments(tmp_path, 0)) == frames
    assert "torn" not in caplog.text
    log.close()
    assert segment_path(tmp_path, log.segment).stat().st_size == total  # the padding cut at the close
    assert list(read_segments(tmp_path, 0)) == frames


def test_a_file_system_refusing_direct_writes_gets_buffered_ones(tmp_path, monkeypatch):
    real_open = os.open

    def refusing(path, flags, *args):
        if flags & getattr(os, "O_DIRECT", 0):
            raise OSError(22, os.strerror(22))  # what tmpfs answers
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", refusing)
    log = ReplayLog(tmp_path, fresh=True)
    assert not log.direct
    log.append(b"one")
    log.sync(log.flush())
    log.append(b"two")
    log.rotate()
    log.append(b"three")
    log.close()
    assert list(read_segments(tmp_path, 0)) == [b"one", b"two", b"three"]
    assert segment_path(tmp_path, 1).stat().st_size == 2 * 8 + 6  # exact: no padding


def test_padding_shorter_than_a_frame_header_reads_as_the_end_not_a_tear(tmp_path, caplog):
    _direct_or_skip(tmp_path)
    log = ReplayLog(tmp_path, fresh=True)
    frame = b"q" * (BLOCK - 8 - 3)  # a commit leaves 3 bytes of padding in the block
    log.append(frame)
    log.sync(log.flush())
    with caplog.at_level("WARNING"):
        assert list(read_segments(tmp_path, 0)) == [frame]
    assert "torn" not in caplog.text
    log.close()


def test_a_full_disk_at_the_direct_probe_still_starts_the_log_and_its_writes_fail_clearly(tmp_path, monkeypatch):
    _direct_or_skip(tmp_path)

    def full(fd, data, offset):
        raise OSError(28, os.strerror(28))

    monkeypatch.setattr(os, "pwrite", full)
    log = ReplayLog(tmp_path, fresh=True)  # the replay must come up (and count the failure), not crash-loop
    assert not log.direct
    log.append(b"x" * 10)
    with pytest.raises(OSError, match="No space"):
        log.sync(log.flush())
    monkeypatch.undo()
    assert log.rotate() == 2 and log.direct  # space again: the next segment probes anew
    log.append(b"y" * 10)
    log.sync(log.flush())
    log.close()
    assert list(read_segments(tmp_path, 0)) == [b"y" * 10]
    with pytest.raises(OSError, match="after close"):
        log.rotate()


def test_a_direct_write_cut_short_is_a_full_disk(tmp_path, monkeypatch):
    _direct_or_skip(tmp_path)
    log = ReplayLog(tmp_path, fresh=True)
    real = os.pwrite
    monkeypatch.setattr(os, "pwrite", lambda fd, data, off: real(fd, data[:BLOCK], off) if len(data) > BLOCK
                        else real(fd, data, off))
    log.append(b"z" * (3 * BLOCK))
    with pytest.raises(OSError, match="wrote 4096 of"):
        log.sync(log.flush())


@pytest.mark.parametrize("direct", [False, True])
def test_a_failed_write_is_raised_at_the_commit_and_the_next_segment_starts_clean(tmp_path, monkeypatch, direct):
    if direct:
        _direct_or_skip(tmp_path)
    log = ReplayLog(tmp_path, fresh=True, direct=direct)
    log.append(b"a" * 50)
    log.sync(log.flush())
    real, calls = os.pwrite, []

    def filling(fd, data, offset):  # a disk filling up: a partial write (buffered), then ENOSPC
        calls.append(len(data))
        if len(calls) > 1 or direct:
            raise OSError(28, os.strerror(28))
        return real(fd, bytes(data)[:5], offset)

    monkeypatch.setattr(os, "pwrite", filling)
    log.append(b"b" * 50)
    token = log.flush()
    with pytest.raises(OSError, match="No space"):
        log.sync(token)  # nothing may be called durable
    with pytest.raises(OSError, match="No space"):
        log.append(b"c" * 50)
    monkeypatch.setattr(os, "pwrite", real)
    assert log.rotate() == 2  # the caller knows of the failure already: no second raise
    log.append(b"d" * 50)
    log.sync(log.flush())
    log.close()
    assert list(read_segments(tmp_path, 0)) == [b"a" * 50, b"d" * 50]  # b ended segment 1 torn (or never came)


def test_a_partial_write_goes_on_from_where_it_stopped(tmp_path, monkeypatch):
    real = os.pwrite
    monkeypatch.setattr(os, "pwrite", lambda fd, data, off: real(fd, bytes(data)[:3], off))  # 3 bytes a call
    log = ReplayLog(tmp_path, fresh=True, direct=False)
    frames = [b"", b"xy" * 20, b"z"]
    for f in frames:
        log.append(f)
    log.sync(log.flush())
    log.close()
    assert list(read_segments(tmp_path, 0)) == frames and log.bytes_written == 3 * 8 + 41


@pytest.mark.parametrize("direct", [False, True])
def test_a_write_failure_no_caller_has_seen_is_raised_by_the_rotation(tmp_path, monkeypatch, direct):
    if direct:
        _direct_or_skip(tmp_path)
    log = ReplayLog(tmp_path, fresh=True, buffer_bytes=10, direct=direct)
    failed = threading.Event()

    def full(fd, data, offset):
        failed.set()
        raise OSError(28, os.strerror(28))

    monkeypatch.setattr(os, "pwrite", full)
    log.append(b"x" * 50)  # passes buffer_bytes: handed to the writer, which fails
    assert failed.wait(10)  # (the writer thread's write, before the disk has room again)
    monkeypatch.undo()
    with pytest.raises(OSError, match="No space"):
        log.rotate()  # else the next commit would call rows durable that are on no disk
    log.append(b"y" * 50)
    log.sync(log.flush())
    log.close()
    assert list(read_segments(tmp_path, 0)) == [b"y" * 50]


_WRITER = """
import struct, sys
from services.replay.log import ReplayLog
log = ReplayLog(sys.argv[1], fresh=True, buffer_bytes=64 << 10)
i = 0
while True:
    log.append(struct.pack("<I", i) + bytes(1000 + (i * 7919) % 20000))
    i += 1
    if i % 40 == 0:
        log.sync(log.flush())
        print(i, flush=True)
"""


def test_a_kill_9_loses_nothing_reported_durable_and_recovery_reads_whole_frames_in_order(tmp_path):
    import signal
    import struct
    import subprocess
    import sys

    from tests.integration.conftest import ROOT

    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        durable = 0
        while durable < 2000:  # a few commits and many size-triggered writes, then a kill at any point
            line = proc.stdout.readline()
            assert line, f"the writer ended early (rc {proc.poll()})"
            durable = int(line)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    got = [struct.unpack_from("<I", p)[0] for p in read_segments(tmp_path, 0)]
    assert got == list(range(len(got))), "frames out of order or missing"
    assert len(got) >= durable, f"{durable} frames were reported durable, {len(got)} recovered"


def test_a_bug_in_the_writer_fails_the_commit_instead_of_hanging_it(tmp_path, monkeypatch):
    log = ReplayLog(tmp_path, fresh=True)

    def broken(fd, data, offset):
        raise TypeError("not a buffer")

    monkeypatch.setattr(os, "pwrite", broken)
    log.append(b"x" * 10)
    with pytest.raises(OSError, match="not a buffer"):
        log.sync(log.flush())


def test_appends_held_back_by_a_slow_disk_are_counted(tmp_path, monkeypatch):
    import time

    log = ReplayLog(tmp_path, fresh=True, buffer_bytes=1000, max_queued_bytes=1000, direct=False)
    real = os.pwrite

    def slow(fd, data, offset):
        time.sleep(0.05)
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", slow)
    assert log.wait_s == 0.0
    for i in range(8):  # each passes buffer_bytes: the writer falls behind and the appends wait for it
        log.append(bytes([i]) * 1200)
    assert log.wait_s > 0.05
    log.sync(log.flush())
    log.close()
    assert list(read_segments(tmp_path, 0)) == [bytes([i]) * 1200 for i in range(8)]


def test_a_commit_whose_segment_was_rotated_since_its_flush_does_not_fsync_a_closed_file(tmp_path, monkeypatch):
    log = ReplayLog(tmp_path, fresh=True)
    log.append(b"x" * 10)
    token = log.flush()
    log.rotate()  # (a snapshot between the commit's flush and its sync): wrote and fsync'ed the frame
    fsyncs: list = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: fsyncs.append(fd) or real(fd))
    log.sync(token)
    assert fsyncs == [] and log.commits == 1
    log.close()
    assert list(read_segments(tmp_path, 0)) == [b"x" * 10]


def test_a_commit_whose_segment_a_failed_rotation_ended_raises_that_failure(tmp_path, monkeypatch):
    log = ReplayLog(tmp_path, fresh=True)
    log.append(b"x" * 10)
    token = log.flush()
    real, calls = os.fsync, []

    def failing_once(fd):
        calls.append(fd)
        if len(calls) == 1:
            raise OSError(5, os.strerror(5))  # the rotation's fsync of the old segment
        return real(fd)

    monkeypatch.setattr(os, "fsync", failing_once)
    with pytest.raises(OSError, match="Input/output"):
        log.rotate()
    with pytest.raises(OSError, match="Input/output"):
        log.sync(token)  # its frames may be on no disk: not durable
    log.append(b"y" * 10)
    log.sync(log.flush())  # the new segment is fine
    log.close()
    assert log.segment == 2
