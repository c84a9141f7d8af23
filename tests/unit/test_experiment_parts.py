"""The experiment package's light parts: status imports no torch/gymnasium/mujoco, reads a results folder's
files, the run folder has one home, and the held-out envs come from the run's [env] section."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.local.experiment.plan import ExperimentPlan, run_folder
from common.local.experiment.status import experiment_status

DEAD_PID = 2**22 + 12345  # above pid_max's largest value (2**22): no such process


def test_status_imports_nothing_heavy():
    code = ("import sys, common.local.experiment.status; "
            "print([m for m in ('torch', 'gymnasium', 'mujoco') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert r.stdout.strip() == "[]"


def test_run_folder():
    assert run_folder(Path("results/x"), "fixed-h", 2) == Path("results/x/runs/fixed-h-s2")
    plan = ExperimentPlan("x", "mac", ("squeezable", "fixed"), 2, 100, 1, 16, 2, 900_000)
    assert plan.run_names() == [("squeezable", 0), ("squeezable", 1), ("fixed", 0), ("fixed", 1)]


def test_status_from_files(tmp_path):
    (tmp_path / "plan.json").write_text(json.dumps({"bodies": ["squeezable", "fixed"], "seeds": 1}))
    done = run_folder(tmp_path, "squeezable", 0)
    done.mkdir(parents=True)
    (done / "done.json").write_text(json.dumps({"teacher": {"success_rate": 0.8}, "student": {"success_rate": 0.6},
                                                "wall_s": 120.0}))
    gone = run_folder(tmp_path, "fixed", 0)
    gone.mkdir(parents=True)
    (gone / "progress.json").write_text(json.dumps({"pid": DEAD_PID, "phase": "student", "steps": 2, "of": 5,
                                                    "time": 0.0}))
    rows = experiment_status(tmp_path)
    assert rows[0] == {"body": "squeezable", "seed": 0, "state": "done", "teacher_success": 0.8,
                       "student_success": 0.6, "wall_min": 2.0}
    assert rows[1]["body"] == "fixed" and rows[1]["state"] == "interrupted"
    assert rows[1]["phase"] == "student" and rows[1]["steps"] == 2 and rows[1]["of"] == 5 and rows[1]["age_s"] > 0


def test_heldout_env_from_the_env_section():
    """The bug it guards against: a configured gap width reached the teacher but not the final evaluation."""
    from common.config import EnvConfig, RunConfig
    from common.local.experiment.heldout import heldout_env
    from common.nets.policy_file import Policy, PolicyFileError

    cfg = RunConfig(env=EnvConfig(gap_width=(0.62, 0.62), start_curriculum=0.6))
    pol = Policy(None, "state", {"morphology": "fixed", "obs_mode": "state"}, {})
    env = heldout_env(cfg, pol, "fixed", 77)
    try:
        u = env.unwrapped
        assert tuple(u.scene_params.gap_width) == (0.62, 0.62)
        assert (u.morphology, u.obs_mode, u.start_curriculum) == ("fixed", "state", 0.0)
        assert env.spec.max_episode_steps == 77
    finally:
        env.close()
    with pytest.raises(PolicyFileError, match="morphology"):
        heldout_env(cfg, pol, "squeezable", 77)


def test_training_wall_time_counts_each_mac_up_session_once_across_logs(tmp_path):
    from datetime import datetime

    from mac.experiment_distributed import first_reaching, last_env_steps, sessions, train_wall_s

    def lines(start: str, minutes: int, steps0: int) -> list[str]:
        t0 = datetime.strptime(start, "%Y-%m-%d %H:%M:%S").timestamp()
        out = []
        for k in range(minutes * 6 + 1):  # a progress line every 10 s
            stamp = datetime.fromtimestamp(t0 + 10 * k).strftime("%Y-%m-%d %H:%M:%S")
            out.append(f"{stamp},000 INFO mac.run: steps {steps0 + 600 * k:,}/100,000  60 steps/s  updates 1")
        return out

    detached = tmp_path / "supervisor.log"
    detached.write_text("\n".join(lines("2026-12-17 10:00:00", 10, 0)) + "\n")
    foreground = tmp_path / "run.experiment.log"  # resumed 20 min later, for 5 min; then a restart 5 s after
    foreground.write_text("\n".join(lines("2026-12-17 10:30:00", 5, 36_000) + ["a line without a stamp"]
                                    + lines("2026-12-17 10:35:05", 1, 54_000)) + "\n")
    spans = sessions(detached, foreground, tmp_path / "missing.log")
    assert len(spans) == 2 and [round(b - a) for a, b in spans] == [600, 365]
    start = spans[0][0]
    assert train_wall_s(spans) == pytest.approx(965.0)
    assert train_wall_s(spans, start + 300) == pytest.approx(300.0)
    assert train_wall_s(spans, start + 1500) == pytest.approx(600.0)  # in the pause: the first session whole
    assert train_wall_s(spans, spans[1][0] + 60) == pytest.approx(660.0)
    assert last_env_steps(detached, foreground) == 54_000 + 600 * 6
    evals = [{"success_rate": 0.5, "env_steps": 10}, {"success_rate": 0.8, "env_steps": 20},
             {"success_rate": 1.0, "env_steps": 30}]
    assert first_reaching(evals, "env_steps") == 20 and first_reaching(evals[:1], "env_steps") is None
