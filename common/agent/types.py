"""The agent's data types: the transition batch and the action size. No I/O, no wire.

The wire (`common.wire.protocol`) encodes these; the buffer, the adder and the learner use them as they are.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

ACT_DIM = 5  # vx, vy, vz, yaw rate, squeeze; each in [-1, 1]
MAX_N_STEPS = 32  # longest n-step window a transition row may span
DEMO_VERSION = -1  # the policy_version of a demonstration row: the scripted pilot acted, no weights did


@dataclass(frozen=True, eq=False)
class TransitionBatch:
    """n transitions, one row each. ``policy_version`` is the weights version that acted (``DEMO_VERSION``, -1:
    a demonstration, flown by the scripted pilot).

    A row may span ``n_steps`` env steps (n-step returns): ``reward`` is then the discounted sum
    r_0 + g r_1 + ... + g^(k-1) r_(k-1) and ``next_obs`` the observation k steps later; the learner
    bootstraps with g^k. ``terminated`` / ``truncated`` say how the window ended.
    """

    obs: np.ndarray  # (n, obs_dim) float32
    action: np.ndarray  # (n, act_dim) float32
    reward: np.ndarray  # (n,) float32
    next_obs: np.ndarray  # (n, obs_dim) float32
    terminated: np.ndarray  # (n,) bool
    truncated: np.ndarray  # (n,) bool
    policy_version: np.ndarray  # (n,) int64
    episode_id: np.ndarray  # (n,) int64
    n_steps: np.ndarray  # (n,) uint8, >= 1
    # The env's privileged state at obs and at next_obs (asymmetric actor-critic: the critics read it, the
    # actor never does); (n, state_dim) float32, state_dim 0 when the run does not carry it.
    state: np.ndarray | None = None  # None: no privileged state (stored as (n, 0))
    next_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        for f in ("state", "next_state"):
            if getattr(self, f) is None:
                object.__setattr__(self, f, np.zeros((len(self.reward), 0), np.float32))

    @property
    def state_dim(self) -> int:
        return int(self.state.shape[1]) if self.state.ndim == 2 else 0

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @classmethod
    def zeros(cls, n: int, obs_dim: int, act_dim: int = ACT_DIM, state_dim: int = 0) -> TransitionBatch:
        """n zero rows (one-step rows: ``n_steps`` is 1)."""
        b = cls(**{f: np.zeros((n, *field_tail(f, obs_dim, act_dim, state_dim)), d) for f, d in FIELD_DTYPES.items()})
        b.n_steps[:] = 1
        return b

    @classmethod
    def concat(cls, batches: Iterable[TransitionBatch]) -> TransitionBatch:
        batches = list(batches)
        if not batches:
            raise ValueError("concat needs at least one batch, got none")
        return cls(**{f: np.concatenate([getattr(b, f) for b in batches]) for f in FIELD_NAMES})

    def select(self, index: Any) -> TransitionBatch:
        """Rows picked by a slice, integer array or mask."""
        return TransitionBatch(**{f: getattr(self, f)[index] for f in FIELD_NAMES})


FIELD_NAMES = tuple(f.name for f in fields(TransitionBatch))
FIELD_DTYPES: dict[str, np.dtype] = {
    "obs": np.dtype("<f4"),
    "action": np.dtype("<f4"),
    "reward": np.dtype("<f4"),
    "next_obs": np.dtype("<f4"),
    "terminated": np.dtype("|b1"),
    "truncated": np.dtype("|b1"),
    "policy_version": np.dtype("<i8"),
    "episode_id": np.dtype("<i8"),
    "n_steps": np.dtype("|u1"),
    "state": np.dtype("<f4"),
    "next_state": np.dtype("<f4"),
}
MATRIX_FIELDS = ("obs", "next_obs", "action", "state", "next_state")  # two-dimensional fields; the rest are (n,)


def field_tail(field: str, obs_dim: int, act_dim: int, state_dim: int = 0) -> tuple[int, ...]:
    """Per-row shape of a TransitionBatch field: ``(obs_dim,)``, ``(act_dim,)``, ``(state_dim,)`` or ``()``."""
    if field in ("obs", "next_obs"):
        return (obs_dim,)
    if field == "action":
        return (act_dim,)
    if field in ("state", "next_state"):
        return (state_dim,)
    return ()
