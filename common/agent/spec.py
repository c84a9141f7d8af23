"""The observation spec: the one place that says what the policy sees and how big its input is.

    spec = ObsSpec.of(config.env)          # obs mode, proprioception, depth shape
    spec.dim                                # 65 for the paper's input: VAE latent (64) + xi
    ObsSpec(obs_mode="state").dim           # the env's privileged state vector (STATE_DIM)
    ObsSpec(obs_mode="state", state_gap=True).dim  # ... with the gap's width and height (state_dim(True))

Depth mode: [VAE latent, xi] (+ `PROPRIO_FIELDS` with proprioception); state mode: the env's state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.nets.vae import LATENT_DIM
from common.sim.camera import DEFAULT_DEPTH_SHAPE
from common.sim.env import PROPRIO_FIELDS, state_dim
from common.sim.registration import OBS_MODES


@dataclass(frozen=True)
class ObsSpec:
    obs_mode: str = "depth"
    proprio: bool = False  # depth mode only: velocity, attitude and the previous action
    state_gap: bool = False  # state mode only: the gap's width and height after the base state
    depth_shape: tuple[int, int] = DEFAULT_DEPTH_SHAPE
    latent_dim: int = LATENT_DIM

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode: expected one of {OBS_MODES}, got {self.obs_mode!r}")

    @classmethod
    def of(cls, env, latent_dim: int = LATENT_DIM) -> ObsSpec:
        """The spec of an `EnvConfig` (or anything with obs_mode, proprio, depth_shape and optionally state_gap)."""
        state = env.obs_mode == "state"
        return cls(obs_mode=env.obs_mode, proprio=bool(env.proprio) and not state, depth_shape=tuple(env.depth_shape),
                   latent_dim=latent_dim, state_gap=bool(getattr(env, "state_gap", False)) and state)

    @property
    def dim(self) -> int:
        """Size of the policy input vector."""
        if self.obs_mode == "state":
            return state_dim(self.state_gap)
        return self.latent_dim + 1 + (len(PROPRIO_FIELDS) if self.proprio else 0)


OBS_DIM = ObsSpec().dim  # the paper's policy input (depth, no proprioception): the wire's and tests' default


def state_obs(raw: list) -> np.ndarray:
    """State-mode observations as the policy's input batch (no camera, no encoder)."""
    return np.stack(raw).astype(np.float32, copy=False)


def privileged_states(envs) -> np.ndarray:
    """The privileged state of every env now, (n, STATE_DIM) float32: the asymmetric critics' input (an actor core's
    `state_fn`; depth-mode envs compute it without rendering)."""
    return np.stack([env.unwrapped.privileged_state() for env in envs]).astype(np.float32, copy=False)
