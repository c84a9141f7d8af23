"""A tiny-budget mac experiment writes every file with the right fields, and resumes without redoing."""

import json
import os
import subprocess
import sys

import pytest

TINY = ("[env]\nmax_episode_steps = 30\n[agent]\nwarmup_steps = 100\nmin_size_to_sample = 100\nbatch_size = 16\n"
        "[eval]\nepisodes = 2\n[teacher]\nn_envs = 4\neval_every = 200\n")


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

    # mac status --experiment: every run finished, none left in flight
    st = subprocess.run([sys.executable, "-m", "mac.cli", "status", "--experiment", str(out), "--json"],
                        capture_output=True, text=True, timeout=120)
    assert st.returncode == 0, st.stderr[-2000:]
    rows = json.loads(st.stdout.strip().splitlines()[-1])
    assert [(r["body"], r["state"]) for r in rows] == [("squeezable", "done"), ("fixed", "done")]
    assert not list(out.glob("runs/*/progress.json")), "a finished run leaves no progress file"


def test_status_of_an_experiment_in_flight(tmp_path):
    """A run's progress file says where it is; a dead writer shows as interrupted, a missing run as waiting."""
    from common.local.experiment.status import ProgressFile, experiment_status

    out = tmp_path / "exp"
    (out / "runs").mkdir(parents=True)
    (out / "plan.json").write_text(json.dumps({"bodies": ["squeezable", "fixed"], "seeds": 2}))
    live = ProgressFile(out / "runs" / "squeezable-s0", every_s=60.0)
    live.update(phase="teacher", steps=4000, of=80_000, train_success=0.2, heldout_success=None, heldout_at=None)
    live.update(steps=8000)  # within every_s: not written yet
    assert json.loads(live.path.read_text())["steps"] == 4000
    live.update(phase="student", steps=1, of=5, heldout_success=0.5, heldout_at="round 1")  # a new phase: written
    dead = ProgressFile(out / "runs" / "fixed-s0")
    dead.state["pid"] = 2**22 + 12345  # above pid_max's default range: no such process
    dead.update(phase="teacher", steps=100, of=200, force=True)
    rows = {(r["body"], r["seed"]): r for r in experiment_status(out)}
    assert rows[("squeezable", 0)]["state"] == "running" and rows[("squeezable", 0)]["phase"] == "student"
    assert rows[("squeezable", 0)]["heldout_success"] == 0.5
    assert rows[("fixed", 0)]["state"] == "interrupted"
    assert rows[("squeezable", 1)]["state"] == rows[("fixed", 1)]["state"] == "waiting"
    with pytest.raises(FileNotFoundError, match="no plan.json"):
        experiment_status(tmp_path)
