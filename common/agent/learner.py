"""Pure DDPG / TD3 core (Lillicrap et al. 2016; Fujimoto et al. 2018). No I/O.

Defaults are DDPG with the MAC paper's Table 1. `algo="td3"` adds twin critics (the smaller
target), target policy smoothing (clipped Gaussian noise on the target action) and delayed actor
and target updates. Rows with `n_steps` = k bootstrap with gamma^k (n-step returns); rows without
that field are one-step.

Asymmetric actor-critic (Pinto et al. 2018, `state_dim` > 0): the critics and their targets take the env's
privileged state (`batch.state`, `batch.next_state`) and the action; the actor and its target take the
observation (`batch.obs`, `batch.next_obs`): Q(s, a) is learned from the state, the actor maximises
Q(s, pi(o)) and its gradient reaches the actor through the observation only.

Calling loop::

    ddpg = DDPG(obs_dim=spec.dim, act_dim=ACT_DIM, config=AgentConfig(), device="cpu", seed=0)
    while training:
        metrics = ddpg.update(sampled_batch)   # any object with TransitionBatch field names
        if time_to_publish:
            publish(ddpg.updates, ddpg.actor_weights())
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Protocol

import numpy as np
import torch

from common.agent.types import MAX_N_STEPS
from common.config import AgentConfig
from common.nets.policy import Actor, Critic, actor_weights_numpy


class Batch(Protocol):
    """What ``update`` reads: numpy arrays named like ``common.agent.types.TransitionBatch``."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    # state, next_state: (n, state_dim) float32, read when the core is asymmetric (state_dim > 0)


def _adam(params, lr: float, weight_decay: float, impl: str) -> torch.optim.Adam:
    kw: dict[str, Any] = {"foreach": impl == "foreach"}
    if impl == "fused":
        kw = {"fused": True}
    return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, **kw)


class DDPG:
    """Actor, critic, their Polyak targets and Adam optimizers; ``update`` does one gradient step."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: AgentConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        state_dim: int = 0,
    ):
        self.config = config = config or AgentConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.state_dim = int(state_dim)  # > 0: asymmetric, the critics read the privileged state
        critic_in = self.state_dim or obs_dim
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} asked for, but torch sees no CUDA GPU; use device='cpu'")
        with torch.random.fork_rng(devices=[]):  # a seed here leaves the global RNG alone
            if seed is not None:
                torch.manual_seed(seed)
            self.actor = Actor(obs_dim, act_dim, config.hidden).to(self.device)
            self.critic = Critic(critic_in, act_dim, config.hidden, config.critic_layer_norm).to(self.device)
            self.twin = config.algo == "td3"
            self.critic2 = (Critic(critic_in, act_dim, config.hidden, config.critic_layer_norm).to(self.device)
                            if self.twin else None)
            self._noise_gen = torch.Generator(device=self.device)
            self._noise_gen.manual_seed(0 if seed is None else int(seed) + 1)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False) if self.twin else None
        self._actor_params = list(self.actor.parameters())
        critics = [self.critic] + ([self.critic2] if self.twin else [])
        critic_targets = [self.critic_target] + ([self.critic2_target] if self.twin else [])
        self._critic_params = [p for c in critics for p in c.parameters()]
        self._online = self._actor_params + self._critic_params
        self._targets = list(self.actor_target.parameters()) + [p for c in critic_targets for p in c.parameters()]
        self.actor_opt = _adam(self._actor_params, config.actor_lr, 0.0, config.adam_impl)
        self.critic_opt = _adam(self._critic_params, config.critic_lr, config.critic_weight_decay, config.adam_impl)
        self.updates = 0
        self.skipped = 0  # updates refused because a loss was not finite (parameters left as they were)
        self._last_actor_loss = torch.zeros((), device=self.device)  # TD3 reports it between actor steps
        # gamma^k for every n-step length a row may have (looked up, not recomputed, per update)
        self._gamma_pow = torch.tensor([config.gamma**k for k in range(MAX_N_STEPS + 1)], device=self.device)

    # ------------------------------------------------------------------------------------ update

    def _tensor(self, x: np.ndarray, name: str, shape: tuple[int, ...], dtype=torch.float32) -> torch.Tensor:
        if not isinstance(x, np.ndarray) or x.shape != shape:
            got = getattr(x, "shape", type(x).__name__)
            raise ValueError(f"batch.{name}: expected a numpy array of shape {shape}, got {got}")
        if not x.flags.writeable:  # torch cannot wrap read-only memory without a warning
            x = x.copy()
        return torch.from_numpy(x).to(self.device, dtype, non_blocking=True)  # no copy when it already fits

    def _tensors(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        n = int(np.shape(batch.obs)[0])
        obs = self._tensor(batch.obs, "obs", (n, self.obs_dim))
        action = self._tensor(batch.action, "action", (n, self.act_dim))
        reward = self._tensor(batch.reward, "reward", (n,))
        next_obs = self._tensor(batch.next_obs, "next_obs", (n, self.obs_dim))
        terminated = self._tensor(batch.terminated, "terminated", (n,))
        if self.state_dim:
            state = self._tensor(getattr(batch, "state", None), "state", (n, self.state_dim))
            next_state = self._tensor(getattr(batch, "next_state", None), "next_state", (n, self.state_dim))
        else:
            state, next_state = obs, next_obs
        steps = getattr(batch, "n_steps", None)
        if steps is None:
            discount = self._gamma_pow[1].expand(n)
        else:
            if not isinstance(steps, np.ndarray) or steps.shape != (n,):
                raise ValueError(f"batch.n_steps: expected a numpy array of shape {(n,)}, got {np.shape(steps)}")
            discount = self._gamma_pow[torch.from_numpy(steps.astype(np.int64)).to(self.device)]
        return obs, action, reward, next_obs, terminated, discount, state, next_state

    def _target_q(self, reward: torch.Tensor, terminated: torch.Tensor, next_obs: torch.Tensor,
                  discount: torch.Tensor, next_state: torch.Tensor):
        # Bootstrap through truncation (time limit) but not through termination (crash, goal). The target
        # actor reads the observation, the target critics the state (the same tensor when not asymmetric).
        with torch.no_grad():
            next_action = self.actor_target(next_obs)
            if self.twin:
                c = self.config
                eps = torch.randn(next_action.shape, generator=self._noise_gen, device=self.device)
                eps = (eps * c.policy_noise).clamp(-c.noise_clip, c.noise_clip)
                next_action = (next_action + eps).clamp(-1.0, 1.0)
                q_next = torch.minimum(self.critic_target(next_state, next_action),
                                       self.critic2_target(next_state, next_action))
            else:
                q_next = self.critic_target(next_state, next_action)
            not_done = 1.0 - terminated.to(torch.float32).unsqueeze(1)
            return reward.unsqueeze(1) + discount.unsqueeze(1) * not_done * q_next

    def target_q(self, batch: Batch) -> np.ndarray:
        """The critic's regression target r + gamma^k * (1 - terminated) * Q'(s', a'), shape (n, 1).

        DDPG: Q' = the target critic, a' = pi'(o'). TD3: Q' = the smaller target critic and a' =
        pi'(o') plus clipped noise (drawn from the core's own generator). s' is the next privileged state
        when asymmetric, else the next observation o'.
        """
        _, _, reward, next_obs, terminated, discount, _, next_state = self._tensors(batch)
        return self._target_q(reward, terminated, next_obs, discount, next_state).cpu().numpy()

    def update(self, batch: Batch) -> dict[str, float]:
        """One critic step; an actor step and a Polyak step (every `policy_delay` updates for TD3)."""
        obs, action, reward, next_obs, terminated, discount, state, next_state = self._tensors(batch)
        target = self._target_q(reward, terminated, next_obs, discount, next_state)

        q = self.critic(state, action)
        td = q - target
        critic_loss = td.square().mean()
        if self.twin:
            critic_loss = critic_loss + (self.critic2(state, action) - target).square().mean()
        if not torch.isfinite(critic_loss):  # a poisoned batch or a diverged critic: change nothing
            return self._skip(critic_loss)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        if not self.twin or self.updates % self.config.policy_delay == 0:
            actor_loss = -self.critic(state, self.actor(obs)).mean()
            if not torch.isfinite(actor_loss):
                return self._skip(actor_loss)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward(inputs=self._actor_params)  # no wasted critic weight gradients
            self.actor_opt.step()
            self.soft_update()
            self._last_actor_loss = actor_loss.detach()
        actor_loss = self._last_actor_loss
        self.updates += 1
        with torch.no_grad():  # one device sync for all metrics
            stacked = [critic_loss, actor_loss, q.mean(), target.mean(), td.abs().mean()]
            values = torch.stack([v.detach() for v in stacked]).tolist()
        return dict(zip(_METRICS, values, strict=True))

    def _skip(self, loss: torch.Tensor) -> dict[str, float]:
        self.skipped += 1
        return {"skipped": 1.0, "losses/critic": float(loss.detach())}

    @torch.no_grad()
    def soft_update(self) -> None:
        """target <- (1 - tau) * target + tau * online, for actor and critic at once.

        One lerp pass (target += tau * (online - target)): ~75 us against ~110 us for
        ``_foreach_mul_`` + ``_foreach_add_`` and ~125 us for a per-parameter loop (CPU, 1 thread).
        """
        torch._foreach_lerp_(self._targets, self._online, self.config.tau)

    # ----------------------------------------------------------------------------------- weights

    def actor_weights(self) -> dict[str, np.ndarray]:
        """A float32 numpy copy of the online actor's weights, for broadcast to actors."""
        return actor_weights_numpy(self.actor)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume. Tensors are live references: save or deepcopy before updating."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "state_dim": self.state_dim,
            "config": dataclasses.asdict(self.config),
            "updates": self.updates,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            **({"critic2": self.critic2.state_dict(), "critic2_target": self.critic2_target.state_dict()}
               if self.twin else {}),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`; dims and hidden sizes must match this instance."""
        got = (state.get("obs_dim"), state.get("act_dim"), state.get("state_dim", 0),
               tuple(state.get("config", {}).get("hidden", ())))
        want = (self.obs_dim, self.act_dim, self.state_dim, self.config.hidden)
        if got != want:
            raise ValueError(f"DDPG state: expected (obs_dim, act_dim, state_dim, hidden) = {want}, got {got}")
        names = ["actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"]
        if self.twin:
            names += ["critic2", "critic2_target"]
        for name in names:
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])


_METRICS = ("losses/critic", "losses/actor", "q/mean", "q/target_mean", "td_error_abs_mean")
