"""The co-design study on tiny budgets, real MuJoCo: the scripted pilot's sweep has every field and the right
slack; over a results folder (one local-runner run, one distributed-runner run) the study writes summary.json's
codesign part, report.md's section, the plots and the robustness table, and resumes without flying again."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from common.agent.sweep import PROFILE_EDGES
from common.config import EnvConfig, RunConfig, save_config
from common.local.experiment.plan import run_folder
from common.local.experiment.study import StudyPlan, run_study, sweep_policy, sweep_scripted
from common.local.experiment.study_report import PLOTS, REPORT_SECTION
from common.nets.policy import Actor
from common.nets.policy_file import policy_settings, save_policy
from common.sim.env import HIT_KINDS, body_width_m

ROW_KEYS = {"gap_width_m", "slack_m", "episodes", "success_rate", "success_ci95", "gap_pass_rate", "collision_rate",
            "collisions_by_kind", "energy_j_mean", "energy_per_success_j", "mean_xi_at_wall", "xi_onset_distance_m",
            "time_squeezed_s", "xi_profile", "wall_s"}


def _quiet(_msg: str) -> None:
    pass


def test_scripted_sweep_every_field_and_slack(tmp_path):
    cfg = RunConfig()
    study = StudyPlan(widths=(0.32, 0.60), episodes=2, seed=900_000, max_steps=250, robust_episodes=0)
    rows = {b: sweep_scripted(tmp_path, cfg, b, study, _quiet) for b in ("squeezable", "fixed")}
    for body, rs in rows.items():
        assert [r["gap_width_m"] for r in rs] == [0.32, 0.60]
        for r in rs:
            assert ROW_KEYS <= set(r) and r["episodes"] == 2
            assert set(r["collisions_by_kind"]) == set(HIT_KINDS)
            assert r["slack_m"] == pytest.approx((r["gap_width_m"] - body_width_m(body)) / 2)
            assert len(r["xi_profile"]["mean_xi"]) == len(r["xi_profile"]["episodes"]) == len(PROFILE_EDGES) - 1
            assert max(r["xi_profile"]["episodes"]) <= 2
    assert rows["fixed"][0]["slack_m"] == pytest.approx((0.32 - 0.470) / 2, abs=1e-3)  # X does not fit
    assert rows["fixed"][0]["gap_pass_rate"] == 0.0 and rows["fixed"][0]["success_rate"] == 0.0
    assert rows["squeezable"][0]["slack_m"] == pytest.approx((0.32 - 0.2463) / 2, abs=1e-3)
    assert rows["squeezable"][0]["gap_pass_rate"] > 0.0  # the pilot squeezes through 0.32 m
    sq = rows["squeezable"][0]
    assert sq["mean_xi_at_wall"] > 0.9 and 0.0 < sq["xi_onset_distance_m"] < 1.2  # squeezes within 1 m of the wall
    prof = dict(zip(PROFILE_EDGES, sq["xi_profile"]["mean_xi"], strict=False))
    assert prof[4.0] == 0.0 and prof[0.0] > 0.9  # wide far from the wall, squeezed at it
    assert all(v in (None, 0.0) for v in rows["fixed"][0]["xi_profile"]["mean_xi"])
    # deterministic for a seed: another folder, the same figures
    again = sweep_scripted(tmp_path / "again", cfg, "squeezable", dataclasses.replace(study, widths=(0.32,)), _quiet)
    assert {k: v for k, v in again[0].items() if k != "wall_s"} == {k: v for k, v in sq.items() if k != "wall_s"}


def _random_policy(path, body: str, obs_mode: str, obs_dim: int) -> None:
    torch.manual_seed(0)
    save_policy(path, Actor(obs_dim, 5, (16, 16)), obs_mode,
                env=policy_settings(EnvConfig(morphology=body, obs_mode=obs_mode)))


@pytest.fixture
def results(tmp_path):
    """A results folder as the runners leave it: squeezable-s0 from the local runner (its student: a state policy
    here, to stay cheap), fixed-s0 from the distributed one (a depth policy), summary.json and report.md. One torch
    thread, as the services run: the VAE's convolutions on two contended cores are slower with more."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = tmp_path / "codesign"
    cfg = RunConfig(env=EnvConfig(max_episode_steps=30))
    save_config(cfg, out)
    local = run_folder(out, "squeezable", 0)
    _random_policy(local / "student" / "student.pt", "squeezable", "state", 21)
    (local / "done.json").write_text(json.dumps({"body": "squeezable", "seed": 0, "teacher_steps": 1000,
                                                 "student_env_steps": 200, "wall_s": 60.0}))
    dist = run_folder(out, "fixed", 0)
    _random_policy(dist / "policy.pt", "fixed", "depth", 65)
    save_config(cfg, dist)
    (dist / "done.json").write_text(json.dumps({"body": "fixed", "seed": 0, "runner": "distributed",
                                                "env_steps": 5000, "wall_s": 120.0}))
    (out / "summary.json").write_text(json.dumps({"best_seed": {"squeezable": 0, "fixed": 0}, "kept": 1}))
    (out / "report.md").write_text("# Experiment `codesign`\n\nthe runner's part\n")
    yield out
    torch.set_num_threads(threads)


def test_study_writes_summary_report_plots_and_resumes(results):
    study = StudyPlan(widths=(0.40, 0.60), episodes=2, seed=3_000_000, max_steps=10, robust_episodes=1)
    run_study(results, study, _quiet)
    s = json.loads((results / "summary.json").read_text())
    assert s["kept"] == 1 and s["best_seed"] == {"squeezable": 0, "fixed": 0}  # the runner's part kept
    c = s["codesign"]
    assert [(r["body"], r["seed"], r["steps"]) for r in c["runs"]] == [("squeezable", 0, 1200), ("fixed", 0, 5000)]
    assert c["runs"][0]["policy"] == "runs/squeezable-s0/student/student.pt"
    assert c["body_width_m"]["fixed"] == pytest.approx(0.470, abs=1e-3)
    for body in ("squeezable", "fixed"):
        pooled = c["bodies"][body]
        assert [w["gap_width_m"] for w in pooled] == [0.40, 0.60] and pooled[0]["runs"] == 1
        assert {"success_rate_mean", "success_rate_sd", "success_ci95", "energy_per_success_j", "xi_profile",
                "mean_xi_at_wall_mean", "xi_onset_distance_m_mean"} <= set(pooled[0])
        assert [w["gap_width_m"] for w in c["scripted"][body]] == [0.40, 0.60]
        assert all(ROW_KEYS <= set(r) for r in c["runs"][0]["sweep"])
    rob = {b: {r["condition"]: r for r in e["conditions"]} for b, e in c["robustness"].items()}
    assert rob["squeezable"]["depth noise 0.02 m"]["skipped"]  # a state policy has no camera
    noisy, clean = rob["fixed"]["depth noise 0.05 m"], rob["fixed"]["clean"]
    assert "skipped" not in noisy and noisy["episodes"] == 1
    assert noisy["mean_return"] != clean["mean_return"]  # the noise reached the depth policy's input
    report = (results / "report.md").read_text()
    assert report.startswith("# Experiment `codesign`\n\nthe runner's part\n") and report.count(REPORT_SECTION) == 1
    assert "| squeezable | 0 | 1,200 |" in report and "| fixed | scripted |" in report and "n/a" in report
    for name in (*PLOTS, "robustness.md", "robustness.json"):
        assert (results / name).stat().st_size > 0, name

    # again: every figure kept (nothing flown), one co-design section; a new width costs only that width
    sweep_file = run_folder(results, "fixed", 0) / "sweep.json"
    mtime = sweep_file.stat().st_mtime_ns
    run_study(results, study, _quiet)
    assert sweep_file.stat().st_mtime_ns == mtime
    assert (results / "report.md").read_text().count(REPORT_SECTION) == 1
    old = {r["gap_width_m"]: r["wall_s"] for r in json.loads(sweep_file.read_text())["rows"]}
    done = json.loads((run_folder(results, "fixed", 0) / "done.json").read_text())
    wider = StudyPlan(widths=(0.40, 0.50, 0.60), episodes=2, seed=3_000_000, max_steps=10, robust_episodes=1)
    rows = sweep_policy(results, done, wider, _quiet)
    assert [r["gap_width_m"] for r in rows] == [0.40, 0.50, 0.60]
    assert rows[0]["wall_s"] == old[0.40] and rows[2]["wall_s"] == old[0.60]  # kept, not flown again
    # other settings (more scenes): flown afresh
    more = StudyPlan(widths=(0.40,), episodes=3, seed=3_000_000, max_steps=10, robust_episodes=0)
    assert [r["episodes"] for r in sweep_policy(results, done, more, _quiet)] == [3]
    # the run trained further: another policy at the same path is flown afresh, not read from the old rows
    kept = sweep_policy(results, done, more, _quiet)[0]["wall_s"]
    torch.manual_seed(1)
    save_policy(run_folder(results, "fixed", 0) / "policy.pt", Actor(65, 5, (16, 16)), "depth",
                env=policy_settings(EnvConfig(morphology="fixed", obs_mode="depth")))
    assert sweep_policy(results, done, more, _quiet)[0]["wall_s"] != kept


def test_cli_help_lists_the_new_options():
    env = {**os.environ, "MUJOCO_GL": "egl", "COLUMNS": "200"}

    def helptext(*cmd):
        r = subprocess.run([sys.executable, "-m", "mac.cli", *cmd, "--help"], capture_output=True, text=True,
                           timeout=120, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout

    text = helptext("eval")
    for opt in ("--depth-noise", "--pixel-dropout", "--gap-lateral", "--gap-z", "--gap-width"):
        assert opt in text, opt
    text = helptext("experiment")
    for opt in ("--study", "--widths", "--width-episodes", "--robust-episodes", "--study-seed"):
        assert opt in text, opt
    assert "--widths" in helptext("sweep") and "--episodes" in helptext("robustness")
