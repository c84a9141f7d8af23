"""Pure per-actor stream bookkeeping: what arrived, in order, what is durable, what was lost. No I/O.

Every actor numbers the rows it publishes (``Stream``: its process incarnation and the index of a
message's first row). The replay stores a message only when it continues the actor's stream; a
message that starts beyond it (its predecessors were dropped while no replay listened) waits for the
actor's resend and is counted ``out_of_order``; rows already stored are ``duplicates`` and dropped.
Rows an actor incarnation had sent but the replay never received are ``lost`` once a new
incarnation of that actor shows up (the old process is gone, nobody can resend them), or when the
actor's ``base`` (the oldest row it still holds) has moved past what the replay received.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

from common.wire.protocol import MAX_INCARNATION, MAX_STREAM_ROW, ActorMark, Stream

log = logging.getLogger(__name__)


@dataclass
class ActorStream:
    incarnation: int
    received: int = 0  # rows stored, in order, from row 0
    durable: int = 0  # rows made durable (the replay's log was fsync'ed past them)
    sent: int = 0  # the furthest row end seen in any message
    logged: int = 0  # rows whose log append succeeded (a group commit makes at most these durable)


class StreamTracker:
    def __init__(self):
        self.actors: dict[str, ActorStream] = {}
        self.lost = 0
        self.duplicates = 0
        self.out_of_order = 0

    def admit(self, actor: str, stream: Stream | None, n: int) -> slice | None:
        """The rows of an n-row message to store, or None to drop it all. Updates the counters."""
        if stream is None:
            return slice(0, n)
        st = self.actors.get(actor)
        if st is None or st.incarnation != stream.incarnation:
            if st is not None:  # that actor process restarted: what it sent beyond `received` is gone
                self.lost += max(0, st.sent - st.received)
            b = stream.base
            st = self.actors[actor] = ActorStream(stream.incarnation, b, b, b, b)
        elif stream.base > st.received:  # the actor no longer holds rows we never got (an older snapshot)
            self.lost += stream.base - st.received
            st.received = st.durable = st.logged = stream.base
        end = stream.first_seq + n
        st.sent = max(st.sent, end)
        if stream.first_seq > st.received:
            self.out_of_order += n
            return None
        if end <= st.received:
            self.duplicates += n
            return None
        skip = st.received - stream.first_seq
        self.duplicates += skip
        st.received = end
        return slice(skip, n)

    def expire(self, actor: str) -> bool:
        """Forget ``actor`` (not heard from for long) once every row it delivered is durable; rows it sent but
        the replay never received are counted lost (nobody will resend them). False: it must wait."""
        st = self.actors.get(actor)
        if st is None:
            return True
        if st.durable < st.received:
            return False
        self.lost += max(0, st.sent - st.received)
        del self.actors[actor]
        return True

    def received_marks(self) -> dict[str, int]:
        return {a: s.received for a, s in self.actors.items()}

    def mark_logged(self, actor: str) -> None:
        """The message just admitted for ``actor`` reached the log (call right after its append)."""
        st = self.actors.get(actor)
        if st is not None:
            st.logged = st.received

    def logged_marks(self) -> dict[str, int]:
        """What a group commit may make durable: rows whose append succeeded, never merely received."""
        return {a: s.logged for a, s in self.actors.items()}

    def make_durable(self, marks: dict[str, int]) -> None:
        """Rows up to ``marks`` (taken before the log's fsync) are now durable."""
        for a, r in marks.items():
            st = self.actors.get(a)
            if st is not None:
                st.durable = max(st.durable, min(r, st.received))

    def all_durable(self) -> None:
        for st in self.actors.values():
            st.durable = st.logged = st.received

    @property
    def missing(self) -> int:
        """Rows sent by live incarnations that the replay does not hold yet (awaiting resend)."""
        return sum(max(0, s.sent - s.received) for s in self.actors.values())

    def marks(self) -> dict[str, ActorMark]:
        return {a: ActorMark(s.incarnation, s.received, s.durable) for a, s in self.actors.items()}

    def state(self) -> dict:
        return {"actors": {a: asdict(s) for a, s in self.actors.items()}, "lost": self.lost,
                "duplicates": self.duplicates, "out_of_order": self.out_of_order}

    @classmethod
    def from_state(cls, state: dict) -> StreamTracker:
        t = cls()
        for a, s in state.get("actors", {}).items():
            try:
                st = ActorStream(**s)
                ok = 0 <= st.incarnation <= MAX_INCARNATION and all(
                    type(v) is int and 0 <= v <= MAX_STREAM_ROW for v in (st.received, st.durable, st.sent, st.logged))
            except TypeError:
                ok = False
            if not ok:  # saved before stream numbers were bounded: it would poison every flow message
                log.error("replay snapshot: actor %r has stream numbers out of bounds (%.200r); dropped", a, s)
                continue
            t.actors[a] = st
        t.lost = int(state.get("lost", 0))
        t.duplicates = int(state.get("duplicates", 0))
        t.out_of_order = int(state.get("out_of_order", 0))
        return t
