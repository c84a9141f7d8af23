"""Pure cores of durability: stream bookkeeping, the replay log's frames, durable two-generation files."""

from __future__ import annotations

import os

import numpy as np
import pytest

from common import persist
from common.agent.spec import OBS_DIM
from common.wire import protocol as P
from services.replay.log import ReplayLog, read_segments, segment_path, segments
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
