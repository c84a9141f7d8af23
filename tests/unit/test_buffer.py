"""ReplayBuffer: FIFO overwrite with wraparound, oversize batches, uniform sampling, snapshots."""

from __future__ import annotations

import io

import numpy as np
import pytest

from common.agent.buffer import ReplayBuffer
from common.wire.protocol import FIELD_NAMES, TransitionBatch

OBS, ACT = 6, 2


def numbered(start: int, n: int) -> TransitionBatch:
    """Rows whose every field encodes the row's global index, so positions can be checked."""
    ids = np.arange(start, start + n)
    return TransitionBatch(
        obs=np.repeat(ids[:, None], OBS, 1).astype(np.float32),
        action=np.repeat(ids[:, None], ACT, 1).astype(np.float32) / 1000,
        reward=ids.astype(np.float32),
        next_obs=np.repeat(ids[:, None] + 1, OBS, 1).astype(np.float32),
        terminated=ids % 3 == 0,
        truncated=ids % 5 == 0,
        policy_version=ids // 10,
        episode_id=ids,
        n_steps=(ids % 3 + 1).astype(np.uint8),
    )


def stored_ids(buf: ReplayBuffer) -> list[int]:
    return sorted(buf.state()["episode_id"].tolist())


def test_add_and_wraparound_keeps_the_newest():
    buf = ReplayBuffer(capacity=5, obs_dim=OBS, act_dim=ACT)
    buf.add(numbered(0, 3))
    assert (buf.size, buf.total_inserted, stored_ids(buf)) == (3, 3, [0, 1, 2])
    buf.add(numbered(3, 4))  # wraps: rows 5 and 6 overwrite 0 and 1
    assert (buf.size, buf.total_inserted, stored_ids(buf)) == (5, 7, [2, 3, 4, 5, 6])
    np.testing.assert_array_equal(buf.state()["episode_id"], [5, 6, 2, 3, 4])
    assert buf.state()["pos"] == 2
    # every field moved together with its row
    st = buf.state()
    np.testing.assert_array_equal(st["obs"][:, 0], st["episode_id"])
    np.testing.assert_array_equal(st["next_obs"][:, 0], st["episode_id"] + 1)
    np.testing.assert_array_equal(st["terminated"], st["episode_id"] % 3 == 0)
    assert len(buf) == 5


def test_batch_larger_than_capacity_keeps_its_newest_rows():
    buf = ReplayBuffer(capacity=4, obs_dim=OBS, act_dim=ACT)
    buf.add(numbered(0, 1))
    buf.add(numbered(1, 10))
    assert (buf.size, buf.total_inserted, stored_ids(buf)) == (4, 11, [7, 8, 9, 10])
    buf.add(numbered(11, 1))  # the oldest (7) goes next
    assert stored_ids(buf) == [8, 9, 10, 11]
    buf.add(numbered(12, 4))  # exactly capacity
    assert stored_ids(buf) == [12, 13, 14, 15]


def test_sample_only_returns_stored_rows_and_fresh_arrays():
    buf = ReplayBuffer(capacity=100, obs_dim=OBS, act_dim=ACT)
    buf.add(numbered(0, 7))
    rng = np.random.default_rng(0)
    s = buf.sample(500, rng)
    assert len(s) == 500 and set(s.episode_id.tolist()) == set(range(7))
    for f in FIELD_NAMES:
        assert getattr(s, f).dtype == buf.state()[f].dtype
    np.testing.assert_array_equal(s.obs[:, 0], s.episode_id)
    s.obs[:] = -1  # a sample is a copy, not a view into the buffer
    assert buf.state()["obs"].min() >= 0


def test_sampling_is_uniform_chi_square():
    buf = ReplayBuffer(capacity=20, obs_dim=OBS, act_dim=ACT)
    buf.add(numbered(0, 35))  # wrapped, so the stored rows are 15..34
    rng = np.random.default_rng(2024)
    ids = np.concatenate([buf.sample(64, rng).episode_id for _ in range(3000)])
    counts = np.bincount(ids - 15, minlength=20)
    assert counts.sum() == 64 * 3000 and len(counts) == 20
    expected = ids.size / 20
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 43.8, f"chi2={chi2:.1f} over 19 dof (p<0.001 threshold 43.8): sampling is not uniform"


def test_validation_errors():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, OBS, ACT)
    buf = ReplayBuffer(10, OBS, ACT)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1, np.random.default_rng(0))
    b = numbered(0, 3)
    with pytest.raises(ValueError, match=r"obs: expected shape \(3, 6\)"):
        buf.add(TransitionBatch(**{**vars(b), "obs": b.obs[:, :4]}))
    with pytest.raises(ValueError, match="terminated: expected dtype bool"):
        buf.add(TransitionBatch(**{**vars(b), "terminated": b.terminated.astype(np.float32)}))
    buf.add(TransitionBatch(**{**vars(b), "reward": b.reward.astype(np.float64)}))  # same kind: cast
    assert buf.state()["reward"].dtype == np.float32
    with pytest.raises(ValueError, match="n: expected"):
        buf.sample(0, np.random.default_rng(0))


def _save_load(state: dict) -> dict:
    """Through a real .npz round trip, as the snapshot writer will do."""
    f = io.BytesIO()
    np.savez(f, **state)
    f.seek(0)
    with np.load(f) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("inserted", [0, 6, 13, 31])
def test_state_round_trip(inserted):
    buf = ReplayBuffer(capacity=10, obs_dim=OBS, act_dim=ACT)
    if inserted:
        buf.add(numbered(0, inserted))
    restored = ReplayBuffer.from_state(_save_load(buf.state()))
    assert (restored.size, restored.capacity, restored.total_inserted) == (
        buf.size,
        buf.capacity,
        buf.total_inserted,
    )
    # the same future: identical adds then identical samples
    for b in (buf, restored):
        b.add(numbered(100, 4))
    assert stored_ids(restored) == stored_ids(buf)
    a, b = buf.sample(50, np.random.default_rng(5)), restored.sample(50, np.random.default_rng(5))
    for f in FIELD_NAMES:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_from_state_rejects_inconsistent_snapshots():
    buf = ReplayBuffer(capacity=10, obs_dim=OBS, act_dim=ACT)
    buf.add(numbered(0, 4))
    st = buf.state()
    with pytest.raises(ValueError, match="missing"):
        ReplayBuffer.from_state({k: v for k, v in st.items() if k != "reward"})
    with pytest.raises(ValueError, match="pos == size"):
        ReplayBuffer.from_state({**st, "pos": 1})
    with pytest.raises(ValueError, match="inconsistent"):
        ReplayBuffer.from_state({**st, "size": 11})
    with pytest.raises(ValueError, match="obs expected shape"):
        ReplayBuffer.from_state({**st, "obs": st["obs"][:2]})
