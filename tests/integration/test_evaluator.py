"""The evaluator in a run: held-out success in `mac status --json`, learner/best.pt replaced atomically and only on a
strictly better evaluation, the same figures for the same weights, never a training seed."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
import torch

from common.config import ConfigError, load_config, training_seeds
from common.nets.policy_file import load_policy
from common.runtime.runs import read_state
from common.wire import bus, protocol
from tests.integration.conftest import wait_until, write_config
from tests.integration.test_mac_up import mac, status_json

EVALUATOR = {"enabled": True, "every_s": 1.0, "episodes": 2, "max_episode_steps": 30}


def _evaluated(run: str, run_dir, n: int) -> dict | None:
    s = status_json(run, run_dir)
    ev = s.get("evaluator") or {}
    return s if (ev.get("evaluations") or 0) >= n and ev.get("eval_success_rate") is not None else None


def _put_evaluation(endpoint: str, run: str, success: float, tensors: dict, version: int,
                    mean_return: float = 1.0) -> None:
    with bus.open_session(mode="client", connect=[endpoint]) as s:
        pub = s.declare_publisher(protocol.Keys(run).evaluation)
        time.sleep(0.5)  # the learner's subscriber must hear of this publisher first
        figs = {k: 0.0 for k in protocol.EVAL_RATES} | {"success_rate": success, "mean_return": mean_return}
        pub.put(protocol.encode_evaluation(version, 10, 950_000, 1234, figs, tensors))
        time.sleep(1.0)


def test_a_tiny_run_shows_held_out_success_in_status_and_keeps_the_best_evaluation(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="ev", evaluator=EVALUATOR,
                          agent={"capacity": 20000, "min_size_to_sample": 64, "hidden": [32, 32]},
                          env={"max_episode_steps": 60})
    run_dir = tmp_path / "runs"
    run = run_dir / "ev"
    up = mac("up", "--actors", "1", "--config", str(config), "--detach")
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        s = wait_until(lambda: _evaluated("ev", run_dir, 2), 150, "two evaluations in mac status")
        ev = s["evaluator"]
        assert 0.0 <= ev["eval_success_rate"] <= 1.0 and 0.0 <= ev["best_success_rate"] <= 1.0
        assert ev["seed"] == 950_000 and ev["episodes_per_eval"] == 2 and ev["eval_env_steps"] >= 0
        assert 0.0 < ev["cpu_share"] < 1.5
        assert "evaluator/0" in s["alive"]
        best = run / "learner" / "best.pt"
        wait_until(lambda: best.exists(), 30, "the learner's best.pt")
        first = load_policy(best)
        assert first.meta["runner"] == "distributed" and first.meta["eval"]["episodes"] == 2
        records = [json.loads(line) for line in (run / "evaluator" / "evals.jsonl").read_text().splitlines()]
        assert len(records) >= 2 and [r["version"] for r in records] == sorted(r["version"] for r in records)

        # kill -9 the evaluator: the supervisor restarts it, and it goes on from its record (count and best kept)
        victim = read_state(run)["services"]["evaluator/0"]["pid"]
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: read_state(run)["services"]["evaluator/0"]["restarts"] == 1, 60, "the evaluator's restart")
        n_before = len((run / "evaluator" / "evals.jsonl").read_text().splitlines())
        s = wait_until(lambda: _evaluated("ev", run_dir, n_before + 1), 90, "an evaluation after the restart")
        assert s["evaluator"]["evaluations"] >= n_before + 1 and s["evaluator"]["pid"] != victim
        assert s["evaluator"]["best_success_rate"] >= max(r["success_rate"] for r in records)

        # A strictly better evaluation replaces best.pt with exactly the weights it flew ...
        shapes = {k: v.shape for k, v in first.actor.state_dict().items()}
        ones = {k: np.full(v, 0.01, np.float32) for k, v in shapes.items()}
        _put_evaluation(endpoint, "ev", 1.0, ones, 10**9)
        wait_until(lambda: load_policy(best).meta["version"] == 10**9, 20, "best.pt replaced by the better one")
        got = load_policy(best)
        assert all(torch.equal(v, torch.full(v.shape, 0.01)) for v in got.actor.state_dict().values())
        assert got.meta["eval"]["success_rate"] == 1.0 and got.meta["env_steps"] == 1234
        # ... an equal or worse one does not, and nothing half-written is left beside it
        halves = {k: np.full(v, 0.02, np.float32) for k, v in shapes.items()}
        _put_evaluation(endpoint, "ev", 1.0, halves, 10**9 + 1)
        _put_evaluation(endpoint, "ev", 0.5, halves, 10**9 + 2, mean_return=500.0)
        assert load_policy(best).meta["version"] == 10**9
        # on equal success (and gap passes) a higher return is better
        _put_evaluation(endpoint, "ev", 1.0, halves, 10**9 + 3, mean_return=2.0)
        wait_until(lambda: load_policy(best).meta["version"] == 10**9 + 3, 20, "best.pt replaced on a higher return")
        assert {p.name for p in best.parent.glob("best*")} <= {"best.pt", "best.pt.prev"}  # no half-written file
        s = status_json("ev", run_dir)
        assert s["learner"]["best_success_rate"] == 1.0 and s["learner"]["best_version"] == 10**9 + 3
    finally:
        down = mac("down", "--run", "ev", "--run-dir", str(run_dir))
    assert down.returncode == 0, down.stderr
    assert "best held-out policy: " in (run / "supervisor.log").read_text()  # mac up says where it is, at the end


def test_the_evaluator_flies_the_same_scenes_every_time_and_never_a_training_seed():
    from common.agent.actor import NetPolicy
    from common.nets.vae import DepthEncoder
    from services.evaluator.server import fly_block

    cfg = load_config(None, {"evaluator.episodes": 2, "evaluator.max_episode_steps": 25}, preset="pixels")
    policy = NetPolicy(cfg.obs_dim, 5, cfg.agent.hidden)
    enc = DepthEncoder.load(None)

    def act(raw):
        return policy.act(enc.policy_obs(raw))

    a, b = fly_block(act, cfg), fly_block(act, cfg)
    assert a == b and a["seed"] == cfg.evaluator.seed and a["episodes"] == 2
    assert all(hi <= cfg.evaluator.seed or cfg.evaluator.seed + 2 <= lo for lo, hi in training_seeds(cfg))
    # a block that overlaps the run's training seeds is refused by the config
    with pytest.raises(ConfigError, match="evaluator.seed"):
        load_config(None, {"seed": 95, "evaluator.seed": 950_000})
    with pytest.raises(ConfigError, match="evaluator.seed"):
        load_config(None, {"seed": 3, "evaluator.seed": 30_000})
    assert load_config(None, {"seed": 10}).evaluator.seed == 950_000  # between its two ranges: allowed
