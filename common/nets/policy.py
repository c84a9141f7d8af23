"""DDPG actor and critic (paper: fully connected 400 then 300, ReLU), and actor-weight transfer."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

FINAL_INIT = 3e-3  # DDPG (Lillicrap et al.): last layer ~ U(-3e-3, 3e-3) so early outputs stay near 0


def _mlp(in_dim: int, hidden: Sequence[int], out_dim: int, layer_norm: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), *([nn.LayerNorm(h)] if layer_norm else []), nn.ReLU()]
        in_dim = h
    last = nn.Linear(in_dim, out_dim)
    nn.init.uniform_(last.weight, -FINAL_INIT, FINAL_INIT)
    nn.init.uniform_(last.bias, -FINAL_INIT, FINAL_INIT)
    layers.append(last)
    return nn.Sequential(*layers)


def _check_dims(obs_dim: int, act_dim: int, hidden: Sequence[int]) -> tuple[int, ...]:
    hidden = tuple(hidden)
    if obs_dim < 1 or act_dim < 1 or not hidden or min(hidden) < 1:
        raise ValueError(
            f"expected positive obs_dim, act_dim and hidden sizes, got {obs_dim}, {act_dim}, {hidden}"
        )
    return hidden


class Actor(nn.Module):
    """obs (n, obs_dim) -> action (n, act_dim) in [-1, 1] (tanh)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, _check_dims(obs_dim, act_dim, hidden)
        self.net = _mlp(obs_dim, self.hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))


class Critic(nn.Module):
    """(obs, action) -> Q (n, 1); the action joins at the input layer (as in SB3).

    `layer_norm` puts a LayerNorm after every hidden linear layer (steadier value estimates).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int],
                 layer_norm: bool = False):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, _check_dims(obs_dim, act_dim, hidden)
        self.net = _mlp(obs_dim + act_dim, self.hidden, 1, layer_norm)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=1))


def weight_shapes(module: nn.Module) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every state-dict entry (the ``expected`` of ``protocol.decode_weights``)."""
    return {k: tuple(v.shape) for k, v in module.state_dict().items()}


def actor_weights_numpy(actor: nn.Module) -> dict[str, np.ndarray]:
    """A float32 snapshot of the actor's weights (copies: later updates do not change it)."""
    return {k: v.detach().to("cpu", torch.float32).numpy().copy() for k, v in actor.state_dict().items()}


def load_actor_weights(actor: nn.Module, weights: Mapping[str, np.ndarray]) -> None:
    """Copy ``weights`` into ``actor`` in place; names and shapes must match exactly."""
    own = actor.state_dict()
    missing, extra = sorted(set(own) - set(weights)), sorted(set(weights) - set(own))
    if missing or extra:
        raise ValueError(f"actor weights: missing {missing}, unexpected {extra}; is the net size the same?")
    bad = [
        f"{k}: expected {tuple(own[k].shape)}, got {np.shape(w)}"
        for k, w in weights.items()
        if tuple(own[k].shape) != np.shape(w)
    ]
    if bad:
        raise ValueError(f"actor weights: shape mismatch ({', '.join(bad)}); do the net sizes agree?")
    with torch.no_grad():
        for k, w in weights.items():
            # torch.tensor copies, so read-only arrays (decoded payload views) are fine.
            own[k].copy_(torch.tensor(np.asarray(w), dtype=own[k].dtype))
