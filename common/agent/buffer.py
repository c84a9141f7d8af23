"""Pure replay ring buffer: preallocated numpy arrays, FIFO overwrite, uniform sampling. No I/O."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.agent.types import FIELD_DTYPES, FIELD_NAMES, TransitionBatch, field_tail

_COUNTERS = ("capacity", "obs_dim", "act_dim", "pos", "size", "total_inserted")
_OPTIONAL_COUNTERS = {"state_dim": 0}  # snapshots written before the privileged state have none


class ReplayBuffer:
    """Holds the newest ``capacity`` transitions. ``sample`` costs O(n), whatever the size."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, state_dim: int = 0):
        for name, v in (("capacity", capacity), ("obs_dim", obs_dim), ("act_dim", act_dim)):
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if not isinstance(state_dim, int | np.integer) or state_dim < 0:
            raise ValueError(f"state_dim: expected an int >= 0, got {state_dim!r}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.state_dim = int(state_dim)  # > 0: rows carry the privileged state (asymmetric actor-critic)
        self._arrays = {
            f: np.zeros((self.capacity, *field_tail(f, obs_dim, act_dim, self.state_dim)), dtype=d)
            for f, d in FIELD_DTYPES.items()
        }
        self._pos = 0  # next row to write
        self.size = 0
        self.total_inserted = 0

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Memory held by the preallocated rows."""
        return sum(a.nbytes for a in self._arrays.values())

    def _check(self, batch: TransitionBatch) -> int:
        n = len(batch)
        for f in FIELD_NAMES:
            arr = getattr(batch, f)
            want = (n, *field_tail(f, self.obs_dim, self.act_dim, self.state_dim))
            if not isinstance(arr, np.ndarray) or arr.shape != want:
                got = getattr(arr, "shape", type(arr).__name__)
                raise ValueError(f"batch.{f}: expected shape {want}, got {got}")
            if not np.can_cast(arr.dtype, FIELD_DTYPES[f], "same_kind"):
                raise ValueError(f"batch.{f}: expected dtype {FIELD_DTYPES[f]}, got {arr.dtype}")
        return n

    def add(self, batch: TransitionBatch) -> None:
        """Append a batch, overwriting the oldest rows; a batch over capacity keeps its newest rows."""
        n = self._check(batch)
        if n == 0:
            return
        skip = max(0, n - self.capacity)  # rows that would be overwritten within this same batch
        m = n - skip
        start = (self._pos + skip) % self.capacity
        first = min(m, self.capacity - start)  # rows before the wrap
        for f in FIELD_NAMES:
            src, dst = getattr(batch, f), self._arrays[f]
            dst[start : start + first] = src[skip : skip + first]
            if first < m:
                dst[: m - first] = src[skip + first :]
        self._pos = (start + m) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self.total_inserted += n

    def sample(self, n: int, rng: np.random.Generator) -> TransitionBatch:
        """``n`` rows drawn uniformly with replacement from the stored rows (fresh arrays)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer; add transitions first")
        if n < 1:
            raise ValueError(f"n: expected >= 1, got {n}")
        idx = rng.integers(0, self.size, size=n)
        return TransitionBatch(**{f: a.take(idx, axis=0) for f, a in self._arrays.items()})

    # ------------------------------------------------------------------------------ snapshots

    def state(self) -> dict[str, np.ndarray | int]:
        """Arrays (views of the stored rows: valid until the next ``add``) and counters."""
        out: dict[str, np.ndarray | int] = {f: a[: self.size] for f, a in self._arrays.items()}
        out.update(
            capacity=self.capacity,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            state_dim=self.state_dim,
            pos=self._pos,
            size=self.size,
            total_inserted=self.total_inserted,
        )
        return out

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> ReplayBuffer:
        """A buffer restored from :meth:`state` (after a save/load round trip)."""
        missing = [k for k in (*FIELD_NAMES, *_COUNTERS) if k not in state and k not in ("state", "next_state")]
        if missing:
            raise ValueError(f"replay state: missing {missing}; was it written by ReplayBuffer.state()?")
        c = {k: int(state[k]) for k in _COUNTERS}
        c.update({k: int(state.get(k, default)) for k, default in _OPTIONAL_COUNTERS.items()})
        buf = cls(c["capacity"], c["obs_dim"], c["act_dim"], c["state_dim"])
        size, pos = c["size"], c["pos"]
        if not 0 <= size <= buf.capacity or not 0 <= pos < buf.capacity or c["total_inserted"] < size:
            raise ValueError(f"replay state: inconsistent counters {c}")
        if size < buf.capacity and pos != size:
            raise ValueError(f"replay state: a buffer not yet full must have pos == size, got {c}")
        for f in FIELD_NAMES:
            want = (size, *field_tail(f, buf.obs_dim, buf.act_dim, buf.state_dim))
            arr = np.asarray(state[f]) if f in state else np.zeros(want, np.float32)  # an older snapshot
            if arr.shape != want:
                raise ValueError(f"replay state: {f} expected shape {want}, got {arr.shape}")
            buf._arrays[f][:size] = arr
        buf._pos, buf.size, buf.total_inserted = pos, size, c["total_inserted"]
        return buf
