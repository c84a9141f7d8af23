"""Asymmetric actor-critic (Pinto et al. 2018): the privileged state beside every transition, through the actor
core, the wire, the buffer and the learner; the critics read the state, the actor only its vision input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.agent.actor import ActorCore, NetPolicy
from common.agent.buffer import ReplayBuffer
from common.agent.learner import DDPG
from common.agent.types import ACT_DIM, TransitionBatch
from common.config import AgentConfig, ConfigError, load_config
from common.wire import protocol as P
from tests.batches import make_batch

OBS, STATE = 7, 4


def _asym_batch(n: int = 16, seed: int = 0) -> TransitionBatch:
    b = make_batch(n, seed, obs_dim=OBS)
    rng = np.random.default_rng(seed + 100)
    return TransitionBatch(**{**vars(b), "state": rng.standard_normal((n, STATE), dtype=np.float32),
                              "next_state": rng.standard_normal((n, STATE), dtype=np.float32),
                              "n_steps": rng.integers(1, 4, n).astype(np.uint8)})


# --------------------------------------------------------------------------------------------------- wire


def test_the_privileged_state_round_trips_through_the_wire_and_is_checked():
    b = _asym_batch()
    m = P.decode_transition_message(P.encode_transitions("a0", b, P.Stream(1, 0, 0)), OBS, ACT_DIM, state_dim=STATE)
    np.testing.assert_array_equal(m.batch.state, b.state)
    np.testing.assert_array_equal(m.batch.next_state, b.next_state)
    reply = P.decode_sample_reply(P.encode_sample_reply(3, b), OBS, ACT_DIM, state_dim=STATE)
    np.testing.assert_array_equal(reply.batch.next_state, b.next_state)
    # a run that carries the state refuses rows without it, and one that does not refuses rows with it
    plain = P.encode_transitions("a0", make_batch(16, obs_dim=OBS))
    with pytest.raises(P.ProtocolError, match="state: shape"):
        P.decode_transition_message(plain, OBS, ACT_DIM, state_dim=STATE)
    with pytest.raises(P.ProtocolError, match="state: shape"):
        P.decode_transition_message(P.encode_transitions("a0", b), OBS, ACT_DIM)
    # bounded like the observations; non-finite values never leave the sender
    big = b.state.copy()
    big[3, 1] = 2 * P.MAX_ABS_OBS
    with pytest.raises(P.ProtocolError, match="state: values must lie"):
        P.decode_transition_message(P.encode_transitions("a0", TransitionBatch(**{**vars(b), "state": big})), OBS,
                                    ACT_DIM, state_dim=STATE)
    nan = b.next_state.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        P.encode_transitions("a0", TransitionBatch(**{**vars(b), "next_state": nan}))
    with pytest.raises(ValueError, match="next_state shape"):
        P.encode_transitions("a0", TransitionBatch(**{**vars(b), "next_state": b.next_state[:, :2]}))


def test_the_buffer_stores_and_samples_the_state_and_reads_older_snapshots():
    buf = ReplayBuffer(32, OBS, ACT_DIM, STATE)
    b = _asym_batch(20)
    buf.add(b)
    s = buf.sample(64, np.random.default_rng(0))
    assert s.state.shape == (64, STATE)
    rows = {tuple(r) for r in b.state.tolist()}
    assert all(tuple(r) in rows for r in s.state.tolist())
    back = ReplayBuffer.from_state({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in buf.state().items()})
    np.testing.assert_array_equal(back.state()["next_state"], b.next_state)
    assert buf.nbytes == 32 * (2 * OBS * 4 + ACT_DIM * 4 + 4 + 1 + 1 + 8 + 8 + 1 + 2 * STATE * 4)
    # a snapshot written before the privileged state existed has neither field nor counter
    plain = ReplayBuffer(32, OBS, ACT_DIM)
    plain.add(make_batch(5, obs_dim=OBS))
    old = {k: v for k, v in plain.state().items() if k not in ("state", "next_state", "state_dim")}
    assert ReplayBuffer.from_state(old).state_dim == 0 and len(ReplayBuffer.from_state(old)) == 5
    with pytest.raises(ValueError, match="state: expected shape"):
        buf.add(make_batch(3, obs_dim=OBS))  # rows without the state, in a buffer that keeps it


def test_the_config_carries_the_state_only_for_asymmetric_vision_runs():
    assert load_config(None, {}).state_dim == 0
    cfg = load_config(None, {"agent.asymmetric": True})
    from common.sim.env import STATE_DIM

    assert cfg.state_dim == STATE_DIM and cfg.obs_dim != STATE_DIM
    with pytest.raises(ConfigError, match="asymmetric"):
        load_config(None, {"agent.asymmetric": True, "env.obs_mode": "state"})


def test_state_gap_gives_the_critics_of_a_vision_run_the_gap_size_and_leaves_the_actor_input_alone():
    from common.agent.spec import ObsSpec, privileged_states
    from common.sim.env import STATE_DIM

    plain = load_config(None, {"agent.asymmetric": True, "env.gap_width": [0.28, 0.70]})
    cfg = load_config(None, {"agent.asymmetric": True, "env.gap_width": [0.28, 0.70], "env.state_gap": True})
    assert cfg.state_dim == STATE_DIM + 2 and plain.state_dim == STATE_DIM
    assert cfg.obs_dim == plain.obs_dim == ObsSpec.of(cfg.env).dim  # the actor still sees depth latents and xi
    env = cfg.env.make()
    try:
        env.reset(seed=3)
        other = plain.env.make()
        assert env.observation_space == other.observation_space
        other.close()
        state = privileged_states([env])
        assert state.shape == (1, STATE_DIM + 2)
        assert state[0, STATE_DIM:] == pytest.approx(env.unwrapped.scene.gap_size, abs=1e-6)
        assert 0.28 <= state[0, STATE_DIM] <= 0.70
    finally:
        env.close()


# ------------------------------------------------------------------------------------------------ learner


def test_the_asymmetric_target_is_r_plus_discounted_target_critic_of_next_state_and_target_actor_of_next_obs():
    """Hand computation on a tiny batch (DDPG: no target noise): y = r + g^k (1 - d) Q'(s', pi'(o'))."""
    cfg = AgentConfig(hidden=(8, 8), gamma=0.9, batch_size=16)
    d = DDPG(OBS, ACT_DIM, cfg, seed=0, state_dim=STATE)
    b = _asym_batch()
    with torch.no_grad():
        a_next = d.actor_target(torch.from_numpy(b.next_obs))
        q_next = d.critic_target(torch.from_numpy(b.next_state), a_next).numpy()[:, 0]
    want = b.reward + 0.9 ** b.n_steps.astype(np.float64) * (1 - b.terminated) * q_next
    np.testing.assert_allclose(d.target_q(b)[:, 0], want, rtol=1e-5, atol=1e-6)
    # the target does not read the next observation through the critic: a state-only change moves it
    other = TransitionBatch(**{**vars(b), "next_state": b.next_state + 1.0})
    assert not np.allclose(d.target_q(other), d.target_q(b))
    # the twin-critic (TD3) core takes the smaller of its two target critics, also on the state
    t = DDPG(OBS, ACT_DIM, AgentConfig(algo="td3", hidden=(8, 8), gamma=0.9, policy_noise=0.0), seed=0,
             state_dim=STATE)
    with torch.no_grad():
        s2, a2 = torch.from_numpy(b.next_state), t.actor_target(torch.from_numpy(b.next_obs))
        q2 = torch.minimum(t.critic_target(s2, a2), t.critic2_target(s2, a2)).numpy()[:, 0]
    np.testing.assert_allclose(t.target_q(b)[:, 0], b.reward + 0.9 ** b.n_steps.astype(np.float64)
                               * (1 - b.terminated) * q2, rtol=1e-5, atol=1e-6)


def test_the_critics_read_the_state_and_the_actor_only_the_vision_input():
    cfg = AgentConfig(hidden=(8, 8), batch_size=16)
    d = DDPG(OBS, ACT_DIM, cfg, seed=0, state_dim=STATE)
    assert d.actor.net[0].in_features == OBS  # the actor (and the policy file) never sees the state
    assert d.critic.net[0].in_features == STATE + ACT_DIM
    b = _asym_batch()
    # the critic's loss does not depend on the observation (only the actor's does) ...
    twin = DDPG(OBS, ACT_DIM, cfg, seed=0, state_dim=STATE)
    m1 = d.update(b)
    m2 = twin.update(TransitionBatch(**{**vars(b), "obs": b.obs * 3.0 + 1.0}))
    assert m1["losses/critic"] == pytest.approx(m2["losses/critic"], rel=1e-6)
    assert m1["losses/actor"] != m2["losses/actor"]  # the actor reads the (changed) observation
    # ... and the actor's gradient reaches it through the observation: d(actor loss)/d(obs) is not zero
    obs = torch.from_numpy(b.obs).requires_grad_(True)
    loss = -d.critic(torch.from_numpy(b.state), d.actor(obs)).mean()
    (g,) = torch.autograd.grad(loss, obs)
    assert float(g.abs().sum()) > 0
    # and a state-dim mismatch is a clear error
    with pytest.raises(ValueError, match="batch.state"):
        d.update(make_batch(16, obs_dim=OBS))


def test_a_checkpoint_of_another_state_dim_is_refused():
    a = DDPG(OBS, ACT_DIM, AgentConfig(hidden=(8, 8)), seed=0, state_dim=STATE)
    b = DDPG(OBS, ACT_DIM, AgentConfig(hidden=(8, 8)), seed=0)
    with pytest.raises(ValueError, match="state_dim"):
        b.load_state_dict(a.state_dict())


# --------------------------------------------------------------------------------------------- actor core


class StateEnv:
    """A fake env for the pure core: obs = [t], privileged state = [t, 10 t]; ends after `length` steps."""

    def __init__(self, length: int):
        self.length, self.t = length, 0
        self.unwrapped = self

    def reset(self, seed=None):
        self.t = 0
        return np.array([0.0], np.float32), {}

    def privileged_state(self):
        return np.array([self.t, 10.0 * self.t], np.float32)

    def step(self, action):
        self.t += 1
        end = self.t >= self.length
        info = {"is_success": end, "gap_passed": False, "outcome": "success" if end else None}
        return np.array([float(self.t)], np.float32), 1.0, end, False, info


def test_rows_carry_the_state_at_their_obs_and_at_their_next_obs_across_n_steps_and_resets():
    from common.agent.spec import privileged_states

    rng = np.random.default_rng(0)
    core = ActorCore([StateEnv(4), StateEnv(6)], lambda raw: np.stack(raw).astype(np.float32), NetPolicy(1, 5, (8,)),
                     None, rng, n_step=2, gamma=0.5, state_fn=privileged_states)
    core.reset([0, 1])
    rows = TransitionBatch.concat([core.step() for _ in range(9)])
    assert rows.state_dim == 2
    # every row: state = [obs, 10 obs] and next_state = [next_obs, 10 next_obs] (the terminal state, not the reset)
    np.testing.assert_array_equal(rows.state, np.c_[rows.obs, 10 * rows.obs])
    np.testing.assert_array_equal(rows.next_state, np.c_[rows.next_obs, 10 * rows.next_obs])
    assert (rows.next_obs[:, 0] - rows.obs[:, 0] == rows.n_steps).all()
    assert rows.terminated.any() and (rows.obs[:, 0] == 0).sum() >= 3  # episodes ended and began again
