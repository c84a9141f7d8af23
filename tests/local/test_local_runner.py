"""The local runner, the teacher and the distiller, in process (Acme's per-agent tests): a seeded run pinned
against the code before the one-agent move, the replay ratio, the teacher's files, DAgger's labels."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from common.agent.spec import ObsSpec
from common.config import load_config
from common.local.distill import Distiller
from common.local.teacher import TeacherTrainer
from common.nets.policy_file import load_policy

# Figures of the teacher before the move (services/learner/teacher.py at d17f594, its own loop), same settings
# and seed: the first 296 rows (the whole warm-up), its first update, and the whole 700-step run. The whole-run
# digest (OLD_DIGEST) held on the machine it was pinned on (2026-12-15) and differs on another CPU (torch's float
# kernels: the warm-up rows and the first update still match); the test checks the run is deterministic instead.
OLD_ROWS, OLD_UPDATES = 698, 402
OLD_DIGEST = "7aca6f39c0e5042bc8f9fa3e9947fdd3aaf6475fb70a327c5f4d16d695a72c91"
OLD_WARMUP_DIGEST = "69dac56bec08544b186a2f5ea9c3c93740af0458337e0c89fad44f55e87e1f0f"
OLD_FIRST_UPDATE = {"losses/critic": 1.7196605205535889, "losses/actor": 0.0004939408972859383,
                    "q/mean": 0.002897469326853752, "q/target_mean": -0.7643788456916809,
                    "td_error_abs_mean": 0.8495309948921204}
def _digest(buffer, k: int) -> str:
    h = hashlib.sha256()
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "n_steps"):
        h.update(np.ascontiguousarray(buffer.state()[name][:k]).tobytes())
    return h.hexdigest()


def _tiny(**extra):
    return load_config(None, {"teacher.steps": 700, "teacher.n_envs": 2, "agent.warmup_steps": 300,
                              "agent.min_size_to_sample": 300, "agent.batch_size": 32, "agent.samples_per_insert": 32.0,
                              "teacher.eval_every": 10**9, "eval.episodes": 1, "agent.hidden": [32, 32], **extra},
                       preset="mac")


def test_a_seeded_run_reproduces_the_code_before_the_move():
    """The local runner (actor core, n-step adder, buffer, rate limiter, learner) replays the old teacher's own
    loop: the warm-up rows exactly, the first update, the rows and updates of the whole run; and a second run with
    the same seed repeats the first bit for bit."""
    tr = TeacherTrainer.from_config(_tiny(), seed=3)
    first = []
    update = tr.ddpg.update
    tr.ddpg.update = lambda b: first.append(update(b)) or first[-1]
    tr.train()
    assert _digest(tr.buffer, 296) == OLD_WARMUP_DIGEST  # same envs, seeds, uniform actions, n-step rows
    assert first[0] == pytest.approx(OLD_FIRST_UPDATE, rel=1e-6)  # same batch drawn, same TD3 step
    assert (len(tr.buffer), tr.ddpg.updates) == (OLD_ROWS, OLD_UPDATES)
    again = TeacherTrainer.from_config(_tiny(), seed=3)
    again.train()
    assert _digest(again.buffer, len(again.buffer)) == _digest(tr.buffer, len(tr.buffer))


def test_updates_follow_env_steps_at_the_replay_ratio():
    tr = TeacherTrainer.from_config(_tiny(**{"agent.samples_per_insert": 16.0, "teacher.steps": 600}), seed=1)
    tr.train()
    lim = tr.runner.limiter
    # one update of 32 for every two env steps from the minimum on, never ahead of the ratio
    assert lim.inserts == tr.steps == 600 and lim.samples == tr.ddpg.updates * 32
    assert tr.ddpg.updates == (600 - 300) * 16 // 32 + 1


def test_teacher_rows_pair_each_obs_with_its_own_action():
    """n-step rows in the teacher's buffer start at the obs the action was taken in."""
    cfg = load_config(None, {"env.max_episode_steps": 30, "teacher.steps": 64, "teacher.n_envs": 2,
                             "agent.warmup_steps": 1000, "agent.n_step": 3, "teacher.eval_every": 10**9})
    tr = TeacherTrainer.from_config(cfg)
    tr.train()
    st = tr.buffer.state()
    obs, act = st["obs"], st["action"]
    # the state vector ends with the previous action: the row after an obs (same env, same episode)
    # carries this row's action there, unless that next row began an episode
    prev = obs[:, -5:]
    matches = sum(np.allclose(prev[j], act[i]) for i in range(len(act)) for j in range(i + 1, min(i + 3, len(act))))
    assert matches >= len(act) * 0.8


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher")
    cfg = _tiny(**{"teacher.steps": 400, "teacher.eval_every": 400, "eval.episodes": 2, "env.max_episode_steps": 40})
    tr = TeacherTrainer.from_config(cfg, seed=0, out=out)
    final = tr.train()
    return out, tr, final


def test_the_teacher_writes_its_policy_and_evaluates_on_held_out_scenes(teacher):
    out, tr, final = teacher
    evals = json.loads((out / "evals.json").read_text())
    assert [e["steps"] for e in evals] == [400] and evals[-1]["eval"] == final["eval"]
    assert final["eval"]["episodes"] == 2
    pol = load_policy(out / "teacher.pt")
    assert pol.obs_mode == "state" and pol.meta["runner"] == "local" and pol.meta["env_steps"] == 400
    assert pol.env == {"morphology": "squeezable", "obs_mode": "state"}
    assert tr.evaluate(2) == final["eval"]  # deterministic for the seed block


def test_dagger_labels_every_state_with_the_teacher_and_aggregates(teacher, tmp_path):
    out, _, _ = teacher
    cfg = load_config(None, {"env.max_episode_steps": 20, "distill.n_envs": 2, "eval.episodes": 2, "eval.n_envs": 2,
                             "env.gap_width": [0.6, 0.6]}, preset="mac")
    pol = load_policy(out / "teacher.pt")
    d = Distiller.from_config(cfg, pol, seed=0, out=tmp_path / "student")
    assert d.env_config.gap_width == (0.6, 0.6)  # the run's [env], not the defaults
    d.run(rounds=2, steps_per_round=16)
    hist = json.loads((tmp_path / "student" / "distill.json").read_text())
    assert [h["round"] for h in hist] == [0, 1] and hist[0]["teacher_share"] == 1.0 and hist[1]["teacher_share"] == 0.2
    assert hist[1]["data"] == 32 and hist[0]["data"] == 16 and d.env_steps == 32
    # every input was labelled with the teacher's action on that state's privileged state
    x = np.concatenate(d.source.inputs)
    assert x.shape == (32, ObsSpec.of(d.env_config).dim)
    y = np.concatenate(d.source.labels)
    assert np.abs(y).max() <= 1.0 and not np.allclose(y, 0)
    student = load_policy(tmp_path / "student" / "student.pt")
    assert student.obs_mode == "depth" and student.env["proprio"] and student.actor.obs_dim == 64 + 1 + 10
    assert student.meta["runner"] == "local" and student.meta["teacher"] == pol.meta
    with torch.inference_mode():
        assert torch.equal(student.actor(torch.from_numpy(x)), d.student(torch.from_numpy(x)))
    d.close()
