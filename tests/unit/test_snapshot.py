"""Replay snapshots: rows, buffer counters and limiter counters survive a save/load round trip."""

import numpy as np

from common.agent.buffer import ReplayBuffer
from common.agent.rate_limiter import RateLimiter
from services.replay.server import load_snapshot, save_snapshot, snapshot_state
from tests.batches import make_batch


def test_snapshot_round_trip_keeps_rows_and_limiter(tmp_path):
    buf = ReplayBuffer(150, 65, 5)
    lim = RateLimiter(samples_per_insert=4.0, min_size_to_sample=10, error_buffer=400.0)
    for seed in range(3):  # 192 rows into 150: wrapped
        b = make_batch(64, seed)
        buf.add(b)
        lim.on_insert(64)
    lim.on_sample(700)
    arrays, meta = snapshot_state(buf, lim, {"rejected": 7})
    buf.add(make_batch(10, 99))  # the copy is not a view: later inserts do not leak into it
    path = tmp_path / "replay.npz"
    save_snapshot(path, arrays, meta)
    assert not list(tmp_path.glob(".*tmp"))  # atomic: no temporary left behind
    got, got_lim, got_meta = load_snapshot(path, dict(samples_per_insert=4.0, min_size_to_sample=10,
                                                       error_buffer=400.0))
    assert got.size == 150 and got.total_inserted == 192 and got_meta["rejected"] == 7
    np.testing.assert_array_equal(got.state()["obs"], arrays["obs"])
    assert (got_lim.inserts, got_lim.samples) == (192, 700)
    assert got_lim.can_sample(64) and got_lim.can_insert(64)
    got.add(make_batch(5, 3))  # and the restored buffer keeps working
    assert got.total_inserted == 197
