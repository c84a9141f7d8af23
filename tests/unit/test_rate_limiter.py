"""RateLimiter: min size, sample/insert ratio both ways, error buffer, batches, state restore."""

from __future__ import annotations

import numpy as np
import pytest

from common.agent.rate_limiter import RateLimiter


def run_greedy(lim: RateLimiter, steps: int, insert_n: int, sample_n: int) -> tuple[int, int, float, float]:
    """Actors and learner each go whenever allowed. Returns (inserted, sampled, min diff, max diff) seen
    once sampling had started."""
    inserted = sampled = 0
    lo, hi = float("inf"), float("-inf")
    for _ in range(steps):
        moved = False
        if lim.can_insert(insert_n):
            lim.on_insert(insert_n)
            inserted += insert_n
            moved = True
        if lim.can_sample(sample_n):
            lim.on_sample(sample_n)
            sampled += sample_n
            moved = True
        if lim.samples:
            lo, hi = min(lo, lim.diff), max(hi, lim.diff)
        if not moved:
            break
    return inserted, sampled, lo, hi


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0, 10, 5), "samples_per_insert"),
        ((float("nan"), 10, 5), "samples_per_insert"),
        ((1.0, 0, 5), "min_size_to_sample"),
        ((1.0, 2.5, 5), "min_size_to_sample"),
        ((1.0, True, 5), "min_size_to_sample"),
        ((4.0, 10, 3.0), r"error_buffer: expected .* >= max\(1, samples_per_insert\) = 4.0"),
        ((0.5, 10, 0.5), "error_buffer"),
        ((1.0, 10, float("inf")), "error_buffer"),
    ],
)
def test_constructor_validation(args, match):
    with pytest.raises(ValueError, match=match):
        RateLimiter(*args)


def test_min_size_gates_sampling_and_inserts_are_free_until_then():
    lim = RateLimiter(samples_per_insert=0.5, min_size_to_sample=100, error_buffer=1.0)
    for _ in range(99):
        assert lim.can_insert(1) and not lim.can_sample(1)
        lim.on_insert(1)
    assert lim.can_insert(1)  # reaching exactly min size is always free
    lim.on_insert(1)
    assert lim.can_sample(1)


def test_ratio_enforced_both_ways_at_the_exact_bounds():
    lim = RateLimiter(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=4.0)
    assert (lim.min_diff, lim.max_diff) == (16.0, 24.0)
    lim.on_insert(10)  # diff = 20
    assert lim.can_sample(4) and not lim.can_sample(5)  # 20 - 4 = 16 >= 16; 15 < 16
    assert lim.can_insert(2) and not lim.can_insert(3)  # 24 <= 24; 26 > 24
    lim.on_sample(4)  # diff = 16: sampling blocked until inserts come
    assert not lim.can_sample(1)
    lim.on_insert(1)  # diff = 18
    assert lim.can_sample(2) and not lim.can_sample(3)
    lim.on_insert(3)  # diff = 24: inserts blocked until samples come
    assert not lim.can_insert(1)
    lim.on_sample(2)
    assert lim.can_insert(1)


@pytest.mark.parametrize(("spi", "eb"), [(1.0, 1.0), (4.0, 8.0), (0.25, 3.0), (8.0, 100.0)])
def test_long_run_ratio_stays_inside_the_error_buffer(spi, eb):
    lim = RateLimiter(samples_per_insert=spi, min_size_to_sample=50, error_buffer=eb)
    inserted, sampled, lo, hi = run_greedy(lim, steps=5000, insert_n=1, sample_n=1)
    assert inserted > 500 and sampled > 500, "neither side may starve"
    assert lo >= lim.min_diff and hi <= lim.max_diff
    assert abs(sampled / inserted - spi) <= (eb + spi * 50) / inserted + 1e-9


def test_wider_error_buffer_allows_more_slack():
    tight = RateLimiter(1.0, 10, 1.0)
    loose = RateLimiter(1.0, 10, 20.0)
    for lim in (tight, loose):
        lim.on_insert(10)
    burst = lambda lim: next(k for k in range(1, 100) if not lim.can_insert(k)) - 1  # noqa: E731
    assert burst(tight) == 1 and burst(loose) == 20


def test_batched_calls_need_a_wide_enough_window():
    # Inserts of 40 and samples of 64 at spi=1: the window must exceed one step of each.
    need = RateLimiter.required_error_buffer(1.0, insert_batch=40, sample_batch=64)
    assert need == 52.0
    stuck = RateLimiter(1.0, 1000, 40.0)  # window [960, 1040]
    stuck.on_insert(1001)  # diff 1001: +40 overshoots 1040, -64 undershoots 960
    assert not stuck.can_insert(40) and not stuck.can_sample(64)
    for start in range(1000, 1000 + 2 * 52 + 1):  # every diff the window can hold
        ok = RateLimiter(1.0, 1000, need)
        ok.on_insert(start)
        ok.on_sample(start - 1000)  # diff = 2000 - start, swept across [948, 1052]
        assert ok.can_insert(40) or ok.can_sample(64), f"stuck at diff {ok.diff}"
    ok = RateLimiter(1.0, 1000, need)
    inserted, sampled, lo, hi = run_greedy(ok, 3000, 40, 64)
    assert inserted > 60_000 and sampled > 60_000
    assert lo >= ok.min_diff and hi <= ok.max_diff


def test_state_round_trip_keeps_both_sides_moving():
    lim = RateLimiter(samples_per_insert=4.0, min_size_to_sample=200, error_buffer=64.0)
    run_greedy(lim, 700, insert_n=8, sample_n=16)
    st = lim.state()
    np_state = {k: np.asarray(v)[()] for k, v in st.items()}  # as if read back by np.load
    restored = RateLimiter.from_state(np_state)
    assert restored.state() == st
    assert (restored.can_insert(8), restored.can_sample(16)) == (lim.can_insert(8), lim.can_sample(16))
    before = (restored.inserts, restored.samples)
    inserted, sampled, lo, hi = run_greedy(restored, 500, insert_n=8, sample_n=16)
    assert inserted > 0 and sampled > 0
    assert restored.inserts == before[0] + inserted and restored.samples == before[1] + sampled
    assert lo >= restored.min_diff and hi <= restored.max_diff


@pytest.mark.parametrize("new_spi", [0.25, 32.0])
def test_restore_with_changed_settings_never_blocks_for_good(new_spi):
    """Reverb #103: stale counters from other settings must not block inserts (or samples) forever."""
    old = RateLimiter(samples_per_insert=4.0, min_size_to_sample=100, error_buffer=16.0)
    run_greedy(old, 2000, insert_n=4, sample_n=4)
    eb = RateLimiter.required_error_buffer(new_spi, 4, 4)
    lim = RateLimiter.from_state(old.state(), samples_per_insert=new_spi, error_buffer=eb)
    assert lim.inserts == old.inserts
    assert lim.min_diff <= lim.diff <= lim.max_diff
    inserted, sampled, _, _ = run_greedy(lim, 1000, insert_n=4, sample_n=4)
    assert inserted > 0 and sampled > 0


def test_from_state_errors():
    st = RateLimiter(1.0, 10, 2.0).state()
    with pytest.raises(ValueError, match="missing"):
        RateLimiter.from_state({k: v for k, v in st.items() if k != "samples"})
    with pytest.raises(ValueError, match="unknown"):
        RateLimiter.from_state(st, ratio=2.0)
    with pytest.raises(ValueError, match=">= 0"):
        RateLimiter.from_state({**st, "inserts": -1})
    with pytest.raises(ValueError, match="n: expected"):
        RateLimiter(1.0, 10, 2.0).can_sample(0)


def test_after_a_crash_the_unknown_samples_count_as_the_whole_allowance():
    lim = RateLimiter(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=20.0)
    lim.on_insert(100)  # the snapshot said 0 samples; the learner may have drawn up to its allowance since
    assert lim.can_sample(30)
    lim.assume_allowance_used()
    assert not lim.can_sample(1) and lim.can_insert(1)  # the learner waits for new inserts, never runs ahead
    lim.on_insert(1)
    assert lim.can_sample(2)
