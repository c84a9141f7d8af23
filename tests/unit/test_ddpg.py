"""DDPG core and nets: learning on a fixed batch, Polyak math, TD targets, state round trip."""

from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
import torch

from common.agent.learner import DDPG
from common.config import AgentConfig
from common.nets.policy import Actor, Critic, actor_weights_numpy, load_actor_weights, weight_shapes
from common.wire import protocol as P
from common.wire.protocol import TransitionBatch
from tests import batches

OBS, ACT = 65, 5


@pytest.fixture(autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def make_batch(n: int = 64, seed: int = 0) -> TransitionBatch:
    return batches.make_batch(n, seed, OBS, ACT, policy_version=0)

def test_config_defaults_are_table_1_and_validated():
    c = AgentConfig()
    assert (c.actor_lr, c.critic_lr, c.tau, c.gamma) == (2.5e-4, 2.5e-3, 0.01, 0.95)
    assert (c.critic_weight_decay, c.batch_size, c.hidden) == (1e-4, 64, (400, 300))
    for bad in ({"tau": 0.0}, {"gamma": 1.5}, {"actor_lr": -1.0}, {"adam_impl": "sgd"}, {"hidden": ()}):
        with pytest.raises(ValueError):
            AgentConfig(**bad)


def test_repeated_updates_on_a_fixed_batch_lower_the_td_error():
    ddpg = DDPG(OBS, ACT, seed=0)
    batch = make_batch()
    first = ddpg.update(batch)
    assert set(first) == {"losses/critic", "losses/actor", "q/mean", "q/target_mean", "td_error_abs_mean"}
    assert all(isinstance(v, float) and np.isfinite(v) for v in first.values())
    for _ in range(50):
        last = ddpg.update(batch)
    assert ddpg.updates == 51
    assert last["td_error_abs_mean"] < 0.3 * first["td_error_abs_mean"]
    assert last["losses/critic"] < 0.1 * first["losses/critic"]


@pytest.mark.parametrize("adam_impl", ["fused", "foreach", "for-loop"])
def test_adam_implementations_agree(adam_impl):
    ref = DDPG(OBS, ACT, AgentConfig(adam_impl="for-loop"), seed=1)
    other = DDPG(OBS, ACT, AgentConfig(adam_impl=adam_impl), seed=1)
    for i in range(3):
        a, b = ref.update(make_batch(seed=i)), other.update(make_batch(seed=i))
    for k in a:
        assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6)


def test_polyak_averaging_matches_hand_computation():
    tau = 0.25
    ddpg = DDPG(OBS, ACT, AgentConfig(tau=tau), seed=0)
    with torch.no_grad():
        for p in ddpg.actor_target.parameters():
            p.fill_(1.0)
        for p in ddpg.actor.parameters():
            p.fill_(3.0)
        for p in ddpg.critic_target.parameters():
            p.fill_(-2.0)
        for p in ddpg.critic.parameters():
            p.fill_(2.0)
    ddpg.soft_update()
    # (1 - 0.25) * 1 + 0.25 * 3 = 1.5 and 0.75 * -2 + 0.25 * 2 = -1.0, exact in float32
    assert all(torch.equal(p, torch.full_like(p, 1.5)) for p in ddpg.actor_target.parameters())
    assert all(torch.equal(p, torch.full_like(p, -1.0)) for p in ddpg.critic_target.parameters())
    assert all(torch.equal(p, torch.full_like(p, 3.0)) for p in ddpg.actor.parameters())  # online untouched
    # and on random weights, against the formula
    fresh = DDPG(OBS, ACT, AgentConfig(tau=0.01), seed=3)
    fresh.update(make_batch())  # online moved away from target
    before = [(t.clone(), o.clone()) for t, o in zip(fresh._targets, fresh._online, strict=True)]
    fresh.soft_update()
    for (t0, o0), t1 in zip(before, fresh._targets, strict=True):
        torch.testing.assert_close(t1, 0.99 * t0 + 0.01 * o0, rtol=1e-6, atol=1e-7)


def test_truncation_bootstraps_and_termination_does_not():
    ddpg = DDPG(OBS, ACT, AgentConfig(gamma=0.9), seed=0)
    with torch.no_grad():  # a target critic with a large, known bias: Q'(s', a') is far from 0
        ddpg.critic_target.net[-1].bias.fill_(10.0)
    b = make_batch(4)
    batch = TransitionBatch(
        **{
            **vars(b),
            "reward": np.array([1.0, 2.0, 3.0, 4.0], np.float32),
            "terminated": np.array([False, False, True, True]),
            "truncated": np.array([False, True, False, True]),
        }
    )
    with torch.no_grad():
        s2 = torch.from_numpy(batch.next_obs)
        q_next = ddpg.critic_target(s2, ddpg.actor_target(s2)).squeeze(1).numpy()
    assert np.all(q_next > 9)
    target = ddpg.target_q(batch)
    assert target.shape == (4, 1)
    np.testing.assert_allclose(target[:2, 0], [1.0 + 0.9 * q_next[0], 2.0 + 0.9 * q_next[1]], rtol=1e-6)
    np.testing.assert_array_equal(target[2:, 0], [3.0, 4.0])  # no bootstrap at all
    metrics = ddpg.update(batch)  # the update regresses onto the same target
    assert metrics["q/target_mean"] == pytest.approx(float(target.mean()), rel=1e-6)


def test_state_dict_round_trip_reproduces_the_next_update():
    a = DDPG(OBS, ACT, seed=0)
    for i in range(4):
        a.update(make_batch(seed=i))
    saved = copy.deepcopy(a.state_dict())
    b = DDPG(OBS, ACT, seed=123)  # different initial weights, overwritten by the load
    b.load_state_dict(saved)
    assert b.updates == a.updates == 4
    batch = make_batch(seed=99)
    ma, mb = a.update(batch), b.update(batch)
    assert ma == mb
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for pa, pb in zip(getattr(a, name).parameters(), getattr(b, name).parameters(), strict=True):
            assert torch.equal(pa, pb), name


def test_load_state_dict_rejects_other_dims():
    small = DDPG(10, 2, AgentConfig(hidden=(8, 8)), seed=0)
    with pytest.raises(ValueError, match="obs_dim, act_dim, state_dim, hidden"):
        DDPG(OBS, ACT, seed=0).load_state_dict(small.state_dict())


def test_update_checks_shapes_and_accepts_read_only_views():
    ddpg = DDPG(OBS, ACT, seed=0)
    b = make_batch(8)
    with pytest.raises(ValueError, match=r"batch.action: expected a numpy array of shape \(8, 5\)"):
        ddpg.update(TransitionBatch(**{**vars(b), "action": b.action[:, :4]}))
    _, decoded = P.decode_transitions(P.encode_transitions("a0", b), OBS, ACT)  # read-only views
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ddpg.update(decoded)


def test_nets_shapes_and_bounds():
    actor, critic = Actor(OBS, ACT, (400, 300)), Critic(OBS, ACT, (400, 300))
    obs = torch.randn(7, OBS) * 1e3
    act = actor(obs)
    assert act.shape == (7, ACT) and act.abs().max() <= 1.0
    assert critic(obs, act).shape == (7, 1)
    assert critic.net[0].in_features == OBS + ACT  # action joins at the input


def test_actor_weights_travel_and_load():
    ddpg = DDPG(OBS, ACT, seed=0)
    ddpg.update(make_batch())
    weights = ddpg.actor_weights()
    version, got = P.decode_weights(P.encode_weights(ddpg.updates, weights), weight_shapes(ddpg.actor))
    remote = Actor(OBS, ACT, (400, 300))
    load_actor_weights(remote, got)
    x = torch.randn(5, OBS)
    assert version == 1
    assert torch.equal(remote(x), ddpg.actor(x))
    snapshot = actor_weights_numpy(ddpg.actor)
    ddpg.update(make_batch(seed=1))  # later updates do not leak into an earlier snapshot
    assert not np.array_equal(snapshot["net.0.weight"], actor_weights_numpy(ddpg.actor)["net.0.weight"])
    with pytest.raises(ValueError, match="shape mismatch"):
        load_actor_weights(Actor(OBS + 1, ACT, (400, 300)), got)
    with pytest.raises(ValueError, match="missing"):
        load_actor_weights(remote, {k: v for k, v in got.items() if k != "net.0.bias"})


def test_n_step_rows_bootstrap_with_gamma_to_the_k():
    ddpg = DDPG(OBS, ACT, AgentConfig(gamma=0.9), seed=0)
    b = make_batch(3)
    batch = TransitionBatch(**{**vars(b), "reward": np.zeros(3, np.float32), "terminated": np.zeros(3, bool),
                               "n_steps": np.array([1, 2, 3], np.uint8)})
    with torch.no_grad():
        s2 = torch.from_numpy(batch.next_obs)
        q_next = ddpg.critic_target(s2, ddpg.actor_target(s2)).squeeze(1).numpy()
    np.testing.assert_allclose(ddpg.target_q(batch)[:, 0], q_next * 0.9 ** np.array([1, 2, 3]), rtol=1e-5)


def test_td3_target_is_the_smaller_twin_with_clipped_smoothing():
    cfg = AgentConfig(gamma=0.5, algo="td3", policy_noise=0.2, noise_clip=0.5)
    ddpg = DDPG(OBS, ACT, cfg, seed=0)
    with torch.no_grad():  # two target critics that differ by a known constant
        ddpg.critic_target.net[-1].bias.fill_(3.0)
        ddpg.critic2_target.net[-1].bias.fill_(-2.0)
    b = make_batch(5)
    batch = TransitionBatch(**{**vars(b), "reward": np.ones(5, np.float32), "terminated": np.zeros(5, bool)})
    gen_state = ddpg._noise_gen.get_state()
    got = ddpg.target_q(batch)[:, 0]
    ddpg._noise_gen.set_state(gen_state)
    with torch.no_grad():  # the same computation by hand, with the same noise draw
        s2 = torch.from_numpy(batch.next_obs)
        a2 = ddpg.actor_target(s2)
        eps = (torch.randn(a2.shape, generator=ddpg._noise_gen) * 0.2).clamp(-0.5, 0.5)
        a2 = (a2 + eps).clamp(-1, 1)
        q1 = ddpg.critic_target(s2, a2).squeeze(1)
        q2 = ddpg.critic2_target(s2, a2).squeeze(1)
    np.testing.assert_allclose(got, 1 + 0.5 * torch.minimum(q1, q2).numpy(), rtol=1e-5)
    assert (q2 < q1).all()  # the min really picked the second critic here


def test_td3_delays_actor_and_target_updates():
    ddpg = DDPG(OBS, ACT, AgentConfig(algo="td3", policy_delay=2), seed=0)
    b = make_batch(16)
    actor0 = [p.clone() for p in ddpg.actor.parameters()]
    ddpg.update(b)  # update 0: actor steps
    actor1 = [p.clone() for p in ddpg.actor.parameters()]
    assert any(not torch.equal(x, y) for x, y in zip(actor0, actor1, strict=True))
    ddpg.update(b)  # update 1: critics only
    assert all(torch.equal(x, y) for x, y in zip(actor1, ddpg.actor.parameters(), strict=True))
    state = ddpg.state_dict()
    other = DDPG(OBS, ACT, AgentConfig(algo="td3", policy_delay=2), seed=1)
    other.load_state_dict(state)
    assert torch.equal(other.critic2.net[0].weight, ddpg.critic2.net[0].weight)


def test_an_update_with_a_non_finite_loss_is_skipped_and_changes_nothing():
    ddpg = DDPG(OBS, ACT, seed=0)
    ddpg.update(make_batch())
    before = copy.deepcopy(ddpg.state_dict())
    poisoned = make_batch(seed=1)
    poisoned.reward[:] = 3e38  # float32 max-ish: its square overflows to inf (the wire refuses it anyway)
    out = ddpg.update(poisoned)
    assert out["skipped"] == 1.0 and ddpg.skipped == 1 and ddpg.updates == 1
    after = ddpg.state_dict()
    for name in ("actor", "critic"):
        for k, v in before[name].items():
            assert torch.equal(v, after[name][k]), (name, k)
    assert all(np.isfinite(w).all() for w in ddpg.actor_weights().values())
