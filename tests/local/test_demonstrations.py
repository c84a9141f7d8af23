"""Demonstrations (`agent.demo_episodes`): the scripted pilot flies each env's first episodes in the shared actor
core, on the real MuJoCo env, and its rows are ordinary rows (shapes, n-step assembly, the wire's checks) marked
with policy_version -1; the local runner trains on them; 0 (the default) changes nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.agent.actor import ActorCore, NetPolicy, Noise
from common.agent.spec import ObsSpec, privileged_states, state_obs
from common.agent.types import ACT_DIM, DEMO_VERSION, TransitionBatch
from common.config import AgentConfig, ConfigError, EnvConfig, load_config, to_toml
from common.local.teacher import TeacherTrainer
from common.sim.scripted import ScriptedPilot
from common.wire import protocol

STATE_DIM = ObsSpec(obs_mode="state").dim


def _env(morphology: str = "squeezable", steps: int = 400):
    return EnvConfig(morphology=morphology, max_episode_steps=steps).make(obs_mode="state")


def _policy(bias: float = 0.5) -> NetPolicy:
    """Weights of version 1 whose actions sit near tanh(bias) everywhere: unlike any pilot's."""
    policy = NetPolicy(STATE_DIM, ACT_DIM, (16,))
    with torch.no_grad():
        policy.net.net[-1].weight.zero_()
        policy.net.net[-1].bias.fill_(bias)
    policy.version = 1
    return policy


def _core(envs, noise: bool = True, **kw) -> ActorCore:
    rng = np.random.default_rng(0)
    return ActorCore(envs, state_obs, kw.pop("policy", None) or _policy(),
                     Noise("gaussian", 0.2, 0.15, len(envs), rng) if noise else None, rng, **kw)


def _fly(core: ActorCore, steps: int) -> tuple[list[TransitionBatch], list[np.ndarray]]:
    """`steps` steps of a one-env core; beside each batch, the pilot's action for the state before the step."""
    pilot = ScriptedPilot.for_env(core.envs[0])
    batches, expected = [], []
    for _ in range(steps):
        expected.append(pilot.act())
        batches.append(core.step())
    return batches, expected


def test_the_first_episode_is_the_pilots_then_the_policy_flies():
    core = _core([_env()], demo_episodes=1)  # noise on, demo_noise off: the pilot's actions as they are
    core.reset([2])
    batches, expected = _fly(core, 215)  # the pilot reaches the person in 204 steps, then the policy flies
    assert all(len(b) == 1 for b in batches)  # one-step rows
    demo = [i for i, b in enumerate(batches) if b.policy_version[0] == DEMO_VERSION]
    assert demo == list(range(len(demo))) and 150 < len(demo) < 215  # the first episode, and it alone
    for i in demo:
        np.testing.assert_array_equal(batches[i].action[0], expected[i])
    assert batches[demo[-1]].terminated[0]
    policy_rows = batches[len(demo):]
    assert [b.policy_version[0] for b in policy_rows] == [1] * len(policy_rows)
    assert batches[len(demo)].episode_id[0] != batches[0].episode_id[0]
    # the policy's actions: its own output (tanh(0.5) in every dimension) plus the noise, not the pilot's
    late = np.concatenate([b.action for b in policy_rows])
    assert np.abs(late - np.tanh(0.5)).max() < 1.2 and np.abs(late - np.tanh(0.5)).mean() > 0.05
    assert not any(np.allclose(b.action[0], expected[len(demo) + k]) for k, b in enumerate(policy_rows))
    st = core.stats()
    assert (st["demo_episodes"], st["demo_steps"], st["demo_success_rate"]) == (1, len(demo), 1.0)
    assert st["episodes"] == 1 and st["success_rate"] is None  # the recent means are the policy's own
    assert st["env_steps"] == 215


@pytest.mark.parametrize("morphology", ["fixed", "fixed-h"])
def test_a_welded_body_is_flown_without_squeezing(morphology):
    core = _core([_env(morphology, steps=40)], demo_episodes=1)
    core.reset([0])
    batches, expected = _fly(core, 30)
    actions = np.concatenate([b.action for b in batches])
    np.testing.assert_array_equal(actions, np.stack(expected))
    assert (actions[:, 4] == -1.0).all()  # the squeeze action says X: the welded body ignores it anyway


def test_demo_noise_puts_the_exploration_noise_on_the_pilots_actions():
    core = _core([_env(steps=40)], demo_episodes=1, demo_noise=True)
    core.reset([0])
    batches, expected = _fly(core, 30)
    diff = np.concatenate([b.action for b in batches]) - np.stack(expected)
    assert (batches[-1].policy_version == DEMO_VERSION).all()
    assert 0.05 < np.abs(diff).mean() < 0.3  # sigma 0.2, clipped at the action bounds


def test_demo_rows_are_ordinary_rows_and_pass_the_wire():
    """n-step rows with the privileged state beside them (the asymmetric layout), as the service sends them."""
    core = _core([_env(steps=40), _env(steps=40)], demo_episodes=1, n_step=3, gamma=0.99,
                 state_fn=privileged_states)
    core.reset([0, 1])
    batch = TransitionBatch.concat([core.step() for _ in range(45)])  # both demo episodes truncate at 40 steps
    demo = batch.select(batch.policy_version == DEMO_VERSION)
    assert len(demo) == 80 and (batch.policy_version[len(demo):] == 1).all()  # every demo step made one row
    assert demo.obs.shape == demo.next_obs.shape == (80, STATE_DIM) and demo.action.shape == (80, ACT_DIM)
    assert demo.state.shape == demo.next_state.shape == (80, STATE_DIM)
    assert set(demo.n_steps.tolist()) == {1, 2, 3} and demo.truncated.sum() == 6 and not demo.terminated.any()
    payload = protocol.encode_transitions("0", demo, protocol.Stream(1, 0, 0))
    back = protocol.decode_transition_message(payload, STATE_DIM, ACT_DIM, state_dim=STATE_DIM).batch
    for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "policy_version", "episode_id",
              "n_steps", "state", "next_state"):
        np.testing.assert_array_equal(getattr(back, f), getattr(demo, f))


def test_zero_demo_episodes_changes_nothing():
    def run(**kw):
        core = _core([_env(steps=30)], **kw)
        core.reset([0])
        return TransitionBatch.concat([core.step() for _ in range(40)]), core.stats()

    (plain, st0), (zero, st1) = run(), run(demo_episodes=0, demo_noise=True)
    for f in ("obs", "action", "reward", "policy_version", "episode_id"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(zero, f))
    assert (plain.policy_version == 1).all() and st0 == st1
    assert (st0["demo_episodes"], st0["demo_steps"], st0["demo_success_rate"]) == (0, 0, None)


def test_the_config_refuses_negative_demo_episodes_and_keeps_the_setting():
    assert AgentConfig().demo_episodes == 0 and not AgentConfig().demo_noise
    with pytest.raises(ConfigError, match=r"agent\.demo_episodes: expected >= 0"):
        load_config(None, {"agent.demo_episodes": -1})
    with pytest.raises(ValueError, match="demo_episodes"):
        _core([_env(steps=10)], demo_episodes=-2)
    cfg = load_config(None, {"agent.demo_episodes": 20, "agent.demo_noise": True})
    assert "demo_episodes = 20" in to_toml(cfg) and "demo_noise = true" in to_toml(cfg)


def test_the_teacher_trains_on_the_demonstrations():
    """`mac teacher`'s trainer (the local runner) reads agent.demo_episodes from the run's config."""
    cfg = load_config(None, {"agent.demo_episodes": 1, "agent.hidden": [32, 32], "agent.batch_size": 32,
                             "agent.min_size_to_sample": 64, "agent.samples_per_insert": 1.0, "agent.warmup_steps": 0,
                             "env.max_episode_steps": 60, "teacher.n_envs": 2, "teacher.steps": 124,
                             "teacher.eval_every": 10**9, "eval.episodes": 1})
    tr = TeacherTrainer.from_config(cfg, seed=0)
    seen = []
    tr.train(lambda steps, stats: seen.append((tr.runner.core.stats()["demo_steps"], f"{stats['train_success']:.2f}")))
    assert seen[59] == (120, "0.00") and seen[-1][0] == 120  # 60 steps of 2 envs flown by the pilot, then the policy
    st = tr.runner.core.stats()
    assert (st["demo_episodes"], st["demo_success_rate"], st["env_steps"]) == (2, 0.0, 124)  # 60 steps: no arrival
    assert len(tr.buffer) == 124 and tr.ddpg.updates > 0  # every row in the buffer, and learnt from
