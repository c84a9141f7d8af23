"""`mac bench` on a tiny budget: every figure is there and positive (speed itself is never asserted)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest

from benchmarks.figures import TINY, run_bench
from common.config import load_config
from mac.bench import plot

REQUIRED = ("actor_overhead_ratio", "learner_ratio", "replay_inserts_per_s", "replay_samples_per_s",
            "vs_sb3_steps_ratio", "durability_ratio", "security_ratio", "system_limit_steps_per_s",
            "system_efficiency")


@pytest.mark.slow
def test_bench_tiny_budget(tmp_path):
    temp = Path(tempfile.gettempdir())
    before = {p: set(temp.glob(p)) for p in ("mac-bench-*", "SB3-*")}
    results = run_bench(load_config(None), TINY)
    for pattern, old in before.items():  # its run folders (replay logs: gigabytes) and SB3's logger folders
        assert set(temp.glob(pattern)) <= old, pattern
    for key in REQUIRED:
        assert results[key] > 0, key
    assert results["bare_actor_steps_per_s"] > 0 and results["actor_service_steps_per_s"] > 0
    assert results["bare_learner_updates_per_s"] > 0 and results["learner_service_updates_per_s"] > 0
    assert results["sb3"]["env_steps_per_s"] > 0 and results["sb3"]["updates_per_s"] > 0
    # The limit is the cores over the three unavoidable costs of a step, each measured in this run.
    parts, lim = results["bare_parts"], results["system_limit"]
    per_step = parts["env_step_ms"] + parts["encode_ms_per_image"] + \
        1e3 / results["bare_learner_updates_per_s"] * lim["updates_per_env_step"]
    assert lim["steps_per_s"] == pytest.approx(lim["cores"] * 1e3 / per_step)
    best = max(s["env_steps_per_s"] for s in results["scaling"])
    assert results["system_efficiency_pooled"] == pytest.approx(best / lim["steps_per_s"])
    assert [(s["actors"], s["envs_per_actor"]) for s in results["scaling"]] == [(1, 1)]
    s = results["scaling"][0]
    # each layout against the bare costs measured just before and just after it: the 2nd and 3rd of 4 here
    assert len(results["bare_parts_runs"]) == len(results["bare_learner_runs"]) == 4
    runs = results["bare_parts_runs"][1:3]
    near = {k: sum(p[k] for p in runs) / 2 for k in ("env_step_ms", "encode_ms_per_image")}
    near_ms = near["env_step_ms"] + near["encode_ms_per_image"] + \
        1e3 / (sum(results["bare_learner_runs"][1:3]) / 2) * lim["updates_per_env_step"]
    assert s["limit_steps_per_s"] == pytest.approx(lim["cores"] * 1e3 / near_ms)
    assert s["efficiency"] == pytest.approx(s["env_steps_per_s"] / s["limit_steps_per_s"])
    assert results["system_efficiency"] == s["efficiency"] and results["system_efficiency_layout"] == [1, 1]
    assert s["env_steps_per_s"] > 0 and s["updates_per_s"] > 0 and s["policy_lag_mean"] is not None
    assert results["actor_nice"] == 5  # the default
    for k in ("learner_wait_share", "actor_throttled_share", "actor_blocked_share"):  # shares of the window
        assert 0.0 <= s[k] <= 1.05, (k, s[k])
    share = s["cpu_share"]  # each role's share of a core over the window (/proc)
    assert share["actors"] > 0 and share["learner"] > 0 and share["replay"] >= 0 and share["router_and_bench"] >= 0
    assert sum(share.values()) <= lim["cores"] * 1.1
    gap = s["cpu_gap_ms_per_env_step"]  # the machine's time an env step, split against the bare costs next to it
    assert gap["total"] == pytest.approx(lim["cores"] * 1e3 / s["env_steps_per_s"])
    assert gap["bare"] == pytest.approx(near_ms)
    parts = ("bare", "actors", "learner", "services", "idle", "other")
    assert sum(gap[k] for k in parts) == pytest.approx(gap["total"])
    for run in results["durability_runs"]["log"]:  # the share of the window the ingest waited for the disk
        assert run["log_wait_share"] >= 0.0 and run["log_direct"] in (True, False)
    assert all(run["log_wait_share"] == 0.0 for run in results["durability_runs"]["no_log"])
    json.dumps(results)  # the --json output is plain JSON
    plot(results, tmp_path / "bench.png")
    assert (tmp_path / "bench.png").stat().st_size > 10_000
