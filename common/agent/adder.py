"""Pure n-step transition assembly, per env, with termination and truncation inside the window. No I/O.

For each env the assembler keeps the last `n` one-step transitions. Once it holds `n`, the oldest
becomes one n-step row: reward R = r_0 + g r_1 + ... + g^(n-1) r_(n-1), next obs = the obs n steps
later, `n_steps` = n. When an episode ends after k < n further steps, every pending row is emitted
with the steps it has: rows of a terminated episode carry `terminated` (no bootstrap), rows of a
truncated one carry `truncated` and bootstrap from the last obs with g^k.

    asm = NStepAssembler(n_envs=2, n=3, gamma=0.99)
    rows = asm.add(env=0, obs=o, action=a, reward=r, next_obs=o2, terminated=False, truncated=False)
    for row in rows: writer.add(row)   # NStepRow(obs, action, reward, next_obs, terminated, truncated, n_steps)
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from common.agent.types import TransitionBatch


class NStepRow(NamedTuple):
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    n_steps: int
    state: np.ndarray | None = None  # the privileged state at obs and at next_obs (asymmetric critics)
    next_state: np.ndarray | None = None


class NStepAssembler:
    def __init__(self, n_envs: int, n: int, gamma: float):
        if n_envs < 1 or n < 1:
            raise ValueError(f"n_envs and n must be >= 1, got {n_envs} and {n}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.n, self.gamma = int(n), float(gamma)
        self._windows: list[deque] = [deque() for _ in range(n_envs)]

    def _row(self, window: deque, next_obs, terminated: bool, truncated: bool, next_state) -> NStepRow:
        obs, action, _, state = window[0]
        ret = 0.0
        for k, (_, _, r, _) in enumerate(window):
            ret += self.gamma**k * r
        return NStepRow(obs, action, ret, next_obs, terminated, truncated, len(window), state, next_state)

    def add(self, env: int, obs, action, reward: float, next_obs, terminated: bool, truncated: bool,
            state=None, next_state=None) -> list[NStepRow]:
        """Record one env step; returns the rows that are complete now (0, 1 or up to n). `state` and
        `next_state` (optional): the privileged state at obs and next_obs, carried like them."""
        w = self._windows[env]
        w.append((obs, action, float(reward), state))
        out: list[NStepRow] = []
        if terminated or truncated:
            while w:
                out.append(self._row(w, next_obs, bool(terminated), bool(truncated and not terminated), next_state))
                w.popleft()
        elif len(w) == self.n:
            out.append(self._row(w, next_obs, False, False, next_state))
            w.popleft()
        return out

    def pending(self, env: int) -> int:
        return len(self._windows[env])

    def clear(self, env: int) -> None:
        """Forget an env's open window (when its episode is abandoned without an end)."""
        self._windows[env].clear()


def rows_to_batch(rows: list[NStepRow], obs_dim: int, act_dim: int, versions=None, episode_ids=None,
                  state_dim: int = 0) -> TransitionBatch:
    """NStepRows (with an optional policy version and episode id per row) as one TransitionBatch; with
    `state_dim` > 0 every row must carry its state and next state."""
    k = len(rows)
    if k == 0:
        return TransitionBatch.zeros(0, obs_dim, act_dim, state_dim)
    states = {}
    if state_dim:
        states = {"state": np.stack([r.state for r in rows]).astype(np.float32, copy=False),
                  "next_state": np.stack([r.next_state for r in rows]).astype(np.float32, copy=False)}
    return TransitionBatch(
        obs=np.stack([r.obs for r in rows]).astype(np.float32, copy=False),
        action=np.stack([r.action for r in rows]).astype(np.float32, copy=False),
        reward=np.array([r.reward for r in rows], np.float32),
        next_obs=np.stack([r.next_obs for r in rows]).astype(np.float32, copy=False),
        terminated=np.array([r.terminated for r in rows], bool),
        truncated=np.array([r.truncated for r in rows], bool),
        policy_version=np.zeros(k, np.int64) if versions is None else np.asarray(versions, np.int64),
        episode_id=np.zeros(k, np.int64) if episode_ids is None else np.asarray(episode_ids, np.int64),
        n_steps=np.array([r.n_steps for r in rows], np.uint8),
        **states,
    )
