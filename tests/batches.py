"""Random but valid transition batches for tests (one maker, so every test builds them alike)."""

from __future__ import annotations

import numpy as np

from common.agent.spec import OBS_DIM
from common.agent.types import ACT_DIM, TransitionBatch


def make_batch(n: int = 64, seed: int = 0, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM,
               policy_version: int | None = None) -> TransitionBatch:
    """`policy_version=None` draws versions at random; an int gives every row that version."""
    rng = np.random.default_rng(seed)
    versions = rng.integers(0, 1000, n) if policy_version is None else np.full(n, policy_version, np.int64)
    return TransitionBatch(
        obs=rng.standard_normal((n, obs_dim), dtype=np.float32),
        action=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        reward=rng.standard_normal(n, dtype=np.float32),
        next_obs=rng.standard_normal((n, obs_dim), dtype=np.float32),
        terminated=rng.random(n) < 0.2,
        truncated=rng.random(n) < 0.2,
        policy_version=versions,
        episode_id=np.arange(n, dtype=np.int64) if policy_version is not None else rng.integers(0, 1 << 40, n),
        n_steps=np.ones(n, np.uint8),
    )
