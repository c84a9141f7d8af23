"""`mac experiment --runner distributed` end to end on a tiny budget: each run trained by `mac up` (with its
evaluator), its best policy flown on the test block, the outputs written; a finished run is kept."""

from __future__ import annotations

import json

from common.nets.policy_file import load_policy
from tests.integration.conftest import write_config
from tests.integration.test_mac_up import mac


def test_a_tiny_distributed_experiment_writes_every_output_and_keeps_finished_runs(tmp_path, endpoint):
    config = write_config(tmp_path, endpoint, run="unused",
                          evaluator={"enabled": True, "every_s": 1.0, "episodes": 2, "max_episode_steps": 30},
                          agent={"capacity": 20000, "min_size_to_sample": 64, "hidden": [32, 32],
                                 "warmup_steps": 100})
    out = tmp_path / "results" / "tiny"
    args = ["experiment", "tiny", "--runner", "distributed", "--bodies", "squeezable", "--seeds", "1", "--steps",
            "700", "--actors", "1", "--eval-episodes", "2", "--eval-max-steps", "40", "--config", str(config),
            "--out", str(out)]
    first = mac(*args, timeout=400)
    assert first.returncode == 0, first.stderr[-3000:]
    assert json.loads(first.stdout.strip().splitlines()[-1])["runner"] == "distributed"
    done = json.loads((out / "runs" / "squeezable-s0" / "done.json").read_text())
    assert done["runner"] == "distributed" and done["run"] == "tiny-squeezable-s0" and 700 <= done["env_steps"] < 720
    assert done["heldout"]["episodes"] == 2 and done["test_seed"] == 2_000_000  # the test block
    assert done["wall_s"] > 0 and done["evals"] and all(e["train_wall_s"] >= 0 for e in done["evals"])
    pol = load_policy(out / "squeezable.pt")
    assert pol.meta["runner"] == "distributed" and pol.obs_mode == "depth" and pol.env["proprio"] is True
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runner"] == "distributed" and summary["heldout"]["squeezable"]["seeds"] == 1
    for f in ("report.md", "heldout_curve.png", "squeezable.toml", "config.toml", "plan.json"):
        assert (out / f).exists(), f
    assert f"| squeezable | 0 | {done['env_steps']:,} | " in (out / "report.md").read_text()
    assert (tmp_path / "runs" / "tiny-squeezable-s0" / "learner" / "checkpoint.pt").exists()  # not in results/
    # a second call keeps the finished run (no new training) and writes the outputs again
    log = tmp_path / "runs" / "tiny-squeezable-s0.experiment.log"  # mac up's output, one session per call
    before = log.read_text()
    assert before.count("started replay/0") == 1
    again = mac(*args, timeout=200)
    assert again.returncode == 0, again.stderr[-3000:]
    assert log.read_text() == before
