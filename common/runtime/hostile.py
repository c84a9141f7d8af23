"""A hostile actor for `mac chaos --hostile`: the attacks one authenticated (or local) client can make on a live
run with the keys an actor may put (its transitions, its stats) and the queries it may make (weights).

    hostile = HostileActor(session, keys, obs_dim, rng, ids=["hostile"], reward_bound=bound)
    hostile.attack("edge_streams")          # one attack; returns how many messages it sent
    hostile.sent                            # {attack: messages} so far

Attacks (the hardening issue's items 2-5): `edge_streams` (stream numbers at the int64 edge, a stream whose
base and first row sit near 2**63), `many_ids` (hundreds of actor ids, one numbered message each, no gaps:
only available where the bus lets the client pick ids), `forged_stats` (stats filed as the replay with
total_inserted = 10**15 on the actor's own stats key), `flood` (batches as fast as the link takes them),
`poison` (in-protocol rewards of 1e4, far beyond what the env can give) and `weights_spam` (weights queries
in a burst). None of them opens a numbered gap in an accepted stream, so the replay's `lost` stays a figure
of the honest actors alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import msgpack
import numpy as np

from common.agent.types import ACT_DIM, TransitionBatch
from common.wire import protocol

ATTACKS = ("edge_streams", "many_ids", "forged_stats", "flood", "poison", "weights_spam")
EDGE = 2**63 - 1


def synthetic_rows(n: int, obs_dim: int, rng: np.random.Generator, reward: float | None = None) -> TransitionBatch:
    """n well-formed rows with in-range values (observations within the state clip, actions in [-1, 1])."""
    b = TransitionBatch.zeros(n, obs_dim)
    b.obs[:] = rng.uniform(-1, 1, b.obs.shape)
    b.next_obs[:] = rng.uniform(-1, 1, b.obs.shape)
    b.action[:] = rng.uniform(-1, 1, (n, ACT_DIM))
    b.reward[:] = rng.normal(size=n) if reward is None else reward
    return b


def raw_transitions(actor: str, batch: TransitionBatch, stream: Sequence[int]) -> bytes:
    """A transitions message with any stream numbers, as a hostile client builds it (no encoder checks)."""
    body = {"actor": actor, "fields": protocol._batch_to_wire(batch), "stream": list(stream),
            "v": protocol.SCHEMA_VERSION, "kind": "transitions"}
    return msgpack.packb(body, use_bin_type=True)


class HostileActor:
    """Sends the attacks through `session` as actor `ids[0]` (and, for `many_ids`, as further ids)."""

    def __init__(self, session, keys: protocol.Keys, obs_dim: int, rng: np.random.Generator, ids: Sequence[str],
                 reward_bound: float, pick_ids: bool = True, many: int = 300, flood_batches: int = 400):
        import zenoh

        self.session, self.keys, self.obs_dim, self.rng = session, keys, obs_dim, rng
        self.id = ids[0]
        self.pick_ids = pick_ids  # False on a locked bus: the router lets an actor use its own keys only
        self.many, self.flood_batches = many, flood_batches
        self.poison_reward = min(protocol.MAX_ABS_REWARD, max(10.0 * reward_bound, 1.0))
        self.block = zenoh.CongestionControl.BLOCK
        self.sent: dict[str, int] = {a: 0 for a in ATTACKS}
        self._inc = int(rng.integers(1, 2**40))

    def available(self) -> tuple[str, ...]:
        return ATTACKS if self.pick_ids else tuple(a for a in ATTACKS if a != "many_ids")

    def _put(self, actor: str, payload: bytes) -> None:
        self.session.put(self.keys.transitions(actor), payload, congestion_control=self.block)

    def attack(self, kind: str) -> int:
        """One attack of `kind`; returns the messages (or queries) it sent."""
        if kind not in self.available():
            raise ValueError(f"attack: expected one of {self.available()}, got {kind!r}")
        n = getattr(self, "_" + kind)()
        self.sent[kind] += n
        return n

    def _edge_streams(self) -> int:
        streams = [(self._inc, EDGE, 0), (self._inc, EDGE - 10, EDGE - 10), (EDGE - 5, 0, 0)]
        for stream in streams:
            self._put(self.id, raw_transitions(self.id, synthetic_rows(16, self.obs_dim, self.rng), stream))
        return len(streams)

    def _many_ids(self) -> int:
        base = int(self.rng.integers(1 << 30))
        for k in range(self.many):
            actor = f"{self.id}-{base + k}"
            batch = synthetic_rows(4, self.obs_dim, self.rng)
            self._put(actor, protocol.encode_transitions(actor, batch, protocol.Stream(self._inc, 0, 0)))
        return self.many

    def _forged_stats(self) -> int:
        forged = protocol.encode_stats("replay", "0", {"total_inserted": 10**15, "size": 10**15, "lost": 0})
        self.session.put(self.keys.stats("actor", self.id), forged)
        return 1

    def _flood(self) -> int:
        payload = protocol.encode_transitions(self.id, synthetic_rows(256, self.obs_dim, self.rng))
        for _ in range(self.flood_batches):
            self._put(self.id, payload)
        return self.flood_batches

    def _poison(self) -> int:
        payload = protocol.encode_transitions(self.id, synthetic_rows(64, self.obs_dim, self.rng, self.poison_reward))
        for _ in range(20):
            self._put(self.id, payload)
        return 20

    def _weights_spam(self) -> int:
        n = 60
        for _ in range(n):
            for _reply in self.session.get(self.keys.weights, timeout=1.0):
                pass
        return n
