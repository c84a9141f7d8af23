"""mac teacher (tiny budget) writes a policy file; mac eval --json reads it; evaluation is
deterministic for a seed; policy files refuse a mismatched env and files that would run code."""

import json
import os
import subprocess
import sys

import pytest
import torch

from common.agent.evaluate import evaluate, wilson_interval
from common.config import EnvConfig
from common.nets.policy_file import PolicyFileError, load_policy

EVAL_KEYS = {"episodes", "success_rate", "success_ci95", "gap_pass_rate", "collision_rate", "timeout_rate",
             "mean_return", "mean_xi_at_wall", "collisions_by_kind", "out_of_bounds_rate"}


def _mac(*args, timeout=300):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "mac.cli", "--log-level", "WARNING", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def teacher_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher")
    cfg = out / "tiny.toml"
    cfg.write_text("[env]\nmax_episode_steps = 60\n[teacher]\nn_envs = 4\neval_every = 1200\n"
                   "[agent]\nwarmup_steps = 400\nmin_size_to_sample = 400\nbatch_size = 32\n[eval]\nepisodes = 4\n")
    r = _mac("teacher", "--out", str(out), "--steps", "1200", "--seed", "3", "--config", str(cfg))
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_teacher_writes_policy_evals_and_curve(teacher_dir):
    for name in ("teacher.pt", "evals.json", "curve.png", "config.toml"):
        assert (teacher_dir / name).stat().st_size > 0, name
    evals = json.loads((teacher_dir / "evals.json").read_text())
    assert evals[-1]["steps"] >= 1200 and EVAL_KEYS <= set(evals[-1]["eval"])
    pol = load_policy(teacher_dir / "teacher.pt")
    assert pol.obs_mode == "state" and pol.env["morphology"] == "squeezable"


def test_mac_eval_json_fields_and_determinism(teacher_dir):
    args = ("eval", "--policy", str(teacher_dir / "teacher.pt"), "--episodes", "4", "--seed", "77",
            "--max-steps", "60", "--json")
    a, b = _mac(*args), _mac(*args)
    assert a.returncode == 0, a.stderr[-2000:]
    ra, rb = json.loads(a.stdout), json.loads(b.stdout)
    assert EVAL_KEYS <= set(ra) and ra["episodes"] == 4
    assert ra == rb  # same policy, same seed: the same result
    assert 0.0 <= ra["success_ci95"][0] <= ra["success_rate"] <= ra["success_ci95"][1] <= 1.0


def test_mac_eval_refuses_a_policy_for_another_env(teacher_dir):
    r = _mac("eval", "--policy", str(teacher_dir / "teacher.pt"), "--morphology", "fixed", "--episodes", "1")
    assert r.returncode != 0 and "trained for another env" in r.stderr


def test_evaluate_does_not_depend_on_batching(teacher_dir):
    pol = load_policy(teacher_dir / "teacher.pt")

    def make():
        return EnvConfig(max_episode_steps=50).make(obs_mode="state")
    one = evaluate(pol.act, make, 5, seed=10, n_envs=1).summary()
    many = evaluate(pol.act, make, 5, seed=10, n_envs=5).summary()
    # batched matmuls round differently in the last bits: outcomes equal, returns to 1e-6, energies and distances
    # (sums over many steps) to 1e-6 relative
    assert one.pop("mean_return") == pytest.approx(many.pop("mean_return"), abs=1e-6)
    for k in ("energy_j_mean", "energy_per_success_j", "time_squeezed_s", "xi_onset_distance_m", "mean_xi_at_wall"):
        a, b = one.pop(k), many.pop(k)
        assert (a is None and b is None) or a == pytest.approx(b, rel=1e-6), k
    assert one == many


def test_policy_file_that_would_run_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    path = tmp_path / "evil.pt"
    torch.save({"format": "mac-policy", "payload": Evil()}, path)
    with pytest.raises(PolicyFileError, match="cannot read"):
        load_policy(path)
    assert not (tmp_path / "pwned").exists()
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    with pytest.raises(PolicyFileError):
        load_policy(tmp_path / "junk.pt")


def test_wilson_interval():
    assert wilson_interval(0, 30)[0] == 0.0 and 0.1 < wilson_interval(0, 30)[1] < 0.13
    lo, hi = wilson_interval(24, 30)
    assert 0.6 < lo < 0.8 < hi < 0.92


def test_distill_writes_a_depth_student_that_mac_eval_accepts(teacher_dir, tmp_path):
    out = tmp_path / "student"
    r = _mac("distill", "--teacher", str(teacher_dir / "teacher.pt"), "--out", str(out), "--rounds", "2",
             "--steps-per-round", "48", "--eval-episodes", "2", "--max-steps", "20")
    assert r.returncode == 0, r.stderr[-2000:]
    hist = json.loads((out / "distill.json").read_text())
    assert [h["round"] for h in hist] == [0, 1] and hist[0]["teacher_share"] == 1.0
    assert hist[1]["data"] > hist[0]["data"] >= 48  # DAgger aggregates
    student = load_policy(out / "student.pt")
    assert student.obs_mode == "depth" and student.env["proprio"] and student.actor.obs_dim == 64 + 1 + 10
    ev = _mac("eval", "--policy", str(out / "student.pt"), "--episodes", "2", "--max-steps", "20", "--json")
    assert ev.returncode == 0, ev.stderr[-2000:]
    assert json.loads(ev.stdout)["episodes"] == 2
