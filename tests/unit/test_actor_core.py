"""ActorCore bookkeeping: rows per step, episode ids, policy versions, termination vs truncation,
an env that resets in the middle of a batch, and n-step rows across an episode end."""

import numpy as np
import torch

from common.agent.actor import ActorCore, LearnerPolicy, NetPolicy, Noise
from common.agent.learner import DDPG
from common.config import AgentConfig
from common.nets.policy import Actor, actor_weights_numpy


class CountingEnv:
    """A fake env for this pure core: obs = [step in episode]; ends after `length` steps."""

    def __init__(self, length: int, terminate: bool):
        self.length, self.terminate = length, terminate
        self.t = 0
        self.resets = 0

    def reset(self, seed=None):
        self.t = 0
        self.resets += 1
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        end = self.t >= self.length
        info = {"is_success": end and self.terminate, "gap_passed": False, "outcome": "success" if end else None}
        return np.array([float(self.t)], np.float32), 1.0, end and self.terminate, end and not self.terminate, info


def _core(envs, n_step=1, policy=None, warmup_steps=0):
    rng = np.random.default_rng(0)
    return ActorCore(envs, lambda raw: np.stack(raw).astype(np.float32), policy or NetPolicy(1, 5, (8,)),
                     Noise("gaussian", 0.1, 0.15, len(envs), rng), rng, n_step=n_step, gamma=0.5,
                     warmup_steps=warmup_steps, episode_base=1000)


def test_one_step_rows_terminated_truncated_and_reset_mid_batch():
    envs = [CountingEnv(3, terminate=True), CountingEnv(5, terminate=False)]
    core = _core(envs)
    core.reset([0, 1])
    batches = [core.step() for _ in range(6)]
    assert [len(b) for b in batches] == [2] * 6
    rows = [(int(b.obs[i, 0]), int(b.next_obs[i, 0]), bool(b.terminated[i]), bool(b.truncated[i]), int(b.episode_id[i]))
            for b in batches for i in range(len(b))]
    env0 = rows[0::2]
    env1 = rows[1::2]
    # env 0 terminates at step 3: the row that ends it points at the terminal obs, the next row is a new episode
    assert env0[2][:4] == (2, 3, True, False)
    assert env0[3][0] == 0 and env0[3][4] != env0[2][4]
    # env 1 is truncated at step 5 (bootstraps), mid-way through env 0's second episode
    assert env1[4][:4] == (4, 5, False, True)
    assert env1[5][0] == 0 and env1[5][4] != env1[4][4]
    assert core.episodes == 3 and envs[0].resets == 3 and envs[1].resets == 2
    assert core.stats()["success_rate"] == 1 / 3 * 2  # env 0's two terminations succeed, env 1's timeout does not
    assert core.stats()["energy_weight"] is None and core.catch_up_env_steps(10) == 0  # envs without an energy term
    assert all(b.n_steps.tolist() == [1, 1] for b in batches)


def test_versions_follow_the_loaded_weights_and_warmup_is_uniform():
    core = _core([CountingEnv(100, terminate=True)])
    core.reset([0])
    first = core.step()
    assert first.policy_version.tolist() == [0]
    other = Actor(1, 5, (8,))
    with torch.no_grad():
        other.net[-1].bias.fill_(0.5)
    core.policy.load(7, actor_weights_numpy(other))
    b = core.step()
    assert b.policy_version.tolist() == [7]
    # with sigma 0.1 noise around tanh(~0.5), every action lands well above 0
    assert (b.action > 0.1).all()


def test_n_step_rows_keep_the_version_and_episode_of_their_first_step():
    env = CountingEnv(4, terminate=True)
    core = _core([env], n_step=3)
    core.reset([0])
    got = [core.step() for _ in range(4)]
    assert [len(b) for b in got] == [0, 0, 1, 3]  # the 4th step ends the episode and flushes 3 rows
    last = got[3]
    assert last.n_steps.tolist() == [3, 2, 1] and last.terminated.all()
    np.testing.assert_allclose(last.reward, [1 + 0.5 + 0.25, 1 + 0.5, 1.0])
    assert len(set(last.episode_id.tolist())) == 1 and got[2].episode_id[0] == last.episode_id[0]


def test_warmup_steps_act_uniformly_even_with_weights():
    policy = NetPolicy(1, 5, (8,))
    with torch.no_grad():
        policy.net.net[-1].bias.fill_(5.0)  # the net says "all +1"
    policy.version = 3
    core = _core([CountingEnv(100, terminate=True)], policy=policy, warmup_steps=4)
    core.reset([0])
    early = np.concatenate([core.step().action for _ in range(4)])
    late = np.concatenate([core.step().action for _ in range(4)])
    assert (early < 0).any() and (late > 0.5).all()  # uniform in [-1, 1] first, then the net's +1 plus noise


def test_the_local_source_reads_the_learners_net_and_changes_nothing_on_it():
    """The local runner acts with the learner's own online actor: no copy, no requires_grad side effect."""
    learner = DDPG(1, 5, AgentConfig(hidden=(8,), batch_size=4), seed=0)
    source = LearnerPolicy(learner)
    core = _core([CountingEnv(100, terminate=True)], policy=source)
    core.reset([0])
    assert core.step().policy_version.tolist() == [0]  # no update yet: uniform
    learner.updates = 2
    b = core.step()
    assert b.policy_version.tolist() == [2]
    assert all(p.requires_grad for p in learner.actor.parameters())  # still trainable
    with torch.no_grad():
        learner.actor.net[-1].bias.fill_(5.0)  # a learner step is seen at once, without any copy
    assert (core.step().action > 0.5).all()
