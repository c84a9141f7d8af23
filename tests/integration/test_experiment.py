"""A tiny-budget mac experiment writes every file with the right fields, and resumes without redoing."""

import json
import os
import subprocess
import sys

import pytest

TINY = ("[env]\nmax_episode_steps = 30\n[teacher]\nn_envs = 4\nwarmup_steps = 100\nbatch_size = 16\n"
        "eval_episodes = 2\neval_every = 200\n")


def _experiment(out, cfg, jobs=1):
    cmd = [sys.executable, "-m", "mac.cli", "--log-level", "WARNING", "experiment", "tiny", "--seeds", "1",
           "--bodies", "squeezable,fixed", "--steps", "200", "--distill-rounds", "1", "--distill-steps", "16",
           "--eval-episodes", "2", "--eval-max-steps", "30", "--config", str(cfg), "--out", str(out),
           "--jobs", str(jobs)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "MUJOCO_GL": "egl"})


@pytest.mark.slow
def test_tiny_experiment_writes_everything_and_resumes(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "exp"
    r = _experiment(out, cfg, jobs=2)  # both runs at once, one process each
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("summary.json", "report.md", "return.png", "train_success.png", "heldout_success.png",
                 "xi_vs_distance.png", "squeeze.gif", "squeezable.pt", "fixed.pt", "config.toml"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert {r["body"] for r in s["runs"]} == {"squeezable", "fixed"}
    for who in ("teacher", "student"):
        for body in ("squeezable", "fixed"):
            a = s[who][body]
            assert {"success_rate", "success_ci95", "gap_pass_rate", "collision_rate", "collisions_by_kind",
                    "mean_return", "seeds"} <= set(a)
    run = s["runs"][0]
    assert {"teacher_steps", "wall_s", "preset", "teacher", "student"} <= set(run) and run["preset"] == "mac"
    assert s["settings"]["env"]["max_episode_steps"] == 30  # every setting is recorded
    report = (out / "report.md").read_text()
    assert "| squeezable | 0 |" in report and "Deviations from the paper" in report

    # resume: finished runs are kept; an unfinished one (no done.json) is redone from scratch
    kept = out / "runs" / "squeezable-s0" / "done.json"
    kept_mtime = kept.stat().st_mtime_ns
    redo = out / "runs" / "fixed-s0"
    (redo / "done.json").unlink()
    (redo / "partial-marker").write_text("x")
    teacher_mtime = (redo / "teacher" / "teacher.pt").stat().st_mtime_ns
    r2 = _experiment(out, cfg)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert kept.stat().st_mtime_ns == kept_mtime
    assert (redo / "done.json").exists() and not (redo / "partial-marker").exists()
    assert (redo / "teacher" / "teacher.pt").stat().st_mtime_ns == teacher_mtime  # its finished teacher kept
