"""`mac chaos` against a live run (real processes): kills go on, the run still reaches max_steps, nothing lost."""

from __future__ import annotations

import json

from common.runtime import runlock
from common.runtime.chaos import ChaosMonitor
from tests.integration.conftest import write_config
from tests.integration.test_mac_up import mac


def test_chaos_monitor_judges_what_it_saw():
    m = ChaosMonitor()
    for v in (10, 20, 30):
        m.on_weights(v)
    m.on_stats("actor", "0", {"pid": 1, "policy_version": 20})
    m.on_stats("actor", "0", {"pid": 2, "policy_version": 0})  # a restarted actor starts at 0: fine
    m.on_stats("learner", "0", {"pid": 5, "updates": 900})
    m.on_stats("learner", "0", {"pid": 6, "updates": 850})
    ok = m.report({"lost": 0, "duplicates": 3}, [], 0, 100, "running")
    assert ok["ok"] and ok["learner_restarts"] == [{"old_updates": 900, "restored_updates": 850, "updates_lost": 50}]
    m.on_weights(25)
    m.on_stats("actor", "0", {"pid": 2, "policy_version": -1 + 0})
    bad = m.report({"lost": 4}, [77], 1000, 500, "stopped")
    assert not bad["ok"] and len(bad["broken"]) == 4 and "version 25 after 30" in bad["backwards"][0]


def test_chaos_run_keeps_every_invariant(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="ch", **{"": {"max_steps": 7000}},
                          agent={"error_buffer": 1e9}, replay={"commit_interval_s": 0.5},
                          actor={"publish_batch": 16, "publish_interval_s": 0.1},
                          learner={"checkpoint_interval_s": 2.0})
    up = mac("up", "--actors", "2", "--config", str(config), "--detach")
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        out = mac("chaos", "--run", "ch", "--run-dir", str(tmp_path / "runs"), "--minutes", "0.5", "--every", "5",
                  "--seed", "3", "--json", timeout=600)
        report = json.loads(out.stdout.strip().splitlines()[-1])
        print("chaos:", report)
        assert out.returncode == 0, (report, out.stderr[-2000:])
        assert report["kills"] >= 4 and report["lost"] == 0 and report["versions_monotonic"]
        assert report["reached_max_steps"] and report["orphans"] == [] and report["run_status"] == "stopped"
    finally:
        mac("down", "--run", "ch", "--run-dir", str(tmp_path / "runs"))
    assert not runlock.holders(tmp_path / "runs" / "ch")


def test_chaos_hostile_mode_keeps_training_and_loses_nothing(tmp_path, endpoint):
    """`mac chaos --hostile` mixes the attacks of one hostile actor into a live run (no kills here): the run keeps
    training, loses no honest row, believes no forged figure, and the refusals are counted."""
    config = write_config(tmp_path, endpoint, run="hc", agent={"error_buffer": 1e9, "min_size_to_sample": 64},
                          replay={"commit_interval_s": 0.5}, actor={"publish_batch": 16, "publish_interval_s": 0.1},
                          learner={"checkpoint_interval_s": 0})
    up = mac("up", "--actors", "2", "--config", str(config), "--detach")
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        out = mac("chaos", "--run", "hc", "--run-dir", str(tmp_path / "runs"), "--minutes", "0.5", "--targets", "none",
                  "--hostile", "--attack-every", "2", "--seed", "1", "--settle", "30", "--json", timeout=600)
        report = json.loads(out.stdout.strip().splitlines()[-1])
        print("hostile chaos:", report)
        assert out.returncode == 0, (report, out.stderr[-2000:])
        h = report["hostile"]
        assert len(h["attacks"]) >= 4, h  # most kinds were tried
        assert h["kept_training"] and not h["forged_stats_believed"] and report["lost"] == 0
        assert h["after"]["updates"] > h["before"]["updates"] and report["kills"] == 0
        refused = h["refused"]
        assert refused["rejected"] + refused["rejected_bounds"] + refused["rejected_rate"] > 0, refused
    finally:
        mac("down", "--run", "hc", "--run-dir", str(tmp_path / "runs"))
    assert not runlock.holders(tmp_path / "runs" / "hc")
