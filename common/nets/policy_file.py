"""A trained policy as one small, self-describing file: actor weights plus what its input needs.

    save_policy(path, actor, obs_mode="state", env={...}, meta={...})
    policy = load_policy(path)            # weights_only load: a file cannot run code
    policy.check_env(env_kwargs)          # a clear error when the env does not match
    actions = policy.act(obs_batch)       # deterministic

`obs_mode` is "state" (the env's privileged STATE_FIELDS vector) or "depth" (the frozen VAE's
latent + xi, as the paper's actor; `vae` names the encoder file and its depth shape).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.nets.policy import Actor

FORMAT = "mac-policy"
FORMAT_VERSION = 1
# env settings a policy depends on: evaluating it on an env that differs in these is refused
ENV_KEYS = ("morphology", "obs_mode", "proprio", "depth_shape", "policy_hz", "max_speed_xy", "max_speed_z",
            "max_yaw_rate", "state_gap")


class PolicyFileError(ValueError):
    pass


class Policy:
    def __init__(self, actor: Actor, obs_mode: str, env: dict, meta: dict):
        self.actor, self.obs_mode, self.env, self.meta = actor, obs_mode, env, meta
        self.encoder = None

    def check_env(self, env_kwargs: dict) -> None:
        bad = [f"{k}: policy {self.env[k]!r}, env {env_kwargs[k]!r}" for k in ENV_KEYS
               if k in self.env and k in env_kwargs and _norm(self.env[k]) != _norm(env_kwargs[k])]
        if bad:
            raise PolicyFileError("the policy was trained for another env (" + "; ".join(bad) + ")")

    def obs_batch(self, observations: list) -> np.ndarray:
        if self.obs_mode == "state":
            return np.stack([np.asarray(o, np.float32) for o in observations])
        if self.encoder is None:
            from common.nets.vae import DepthEncoder

            self.encoder = DepthEncoder.load(self.meta.get("vae_path") or None)
        return self.encoder.policy_obs(observations)

    @torch.inference_mode()
    def act(self, observations: list) -> np.ndarray:
        x = torch.from_numpy(self.obs_batch(observations))
        return self.actor(x).numpy()


def _norm(v):
    return list(v) if isinstance(v, tuple | list) else v


def policy_settings(env, obs_mode: str | None = None) -> dict:
    """The env settings a policy file records, from an `EnvConfig` (one way for every runner): morphology
    and obs mode, plus the depth shape and proprioception of a depth policy, and `state_gap` of a state policy
    that sees the gap's size (only when on: files written before it existed read as off)."""
    obs_mode = obs_mode or env.obs_mode
    out = {"morphology": env.morphology, "obs_mode": obs_mode}
    if obs_mode == "depth":
        out.update(depth_shape=list(env.depth_shape), proprio=bool(env.proprio))
    elif getattr(env, "state_gap", False):
        out["state_gap"] = True
    return out


def policy_meta(runner: str, seed: int, env_steps: int | None, **extra) -> dict:
    """What a policy file says of its training: `runner` ("local" or "distributed"), seed, env steps (None:
    not known where the file is written), and more."""
    if runner not in ("local", "distributed"):
        raise ValueError(f"runner: expected local or distributed, got {runner!r}")
    return {"runner": runner, "seed": int(seed), "env_steps": None if env_steps is None else int(env_steps), **extra}


def save_policy(path: Path | str, actor: Actor, obs_mode: str, env: dict, meta: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "obs_mode": obs_mode,
        "obs_dim": actor.obs_dim,
        "act_dim": actor.act_dim,
        "hidden": list(actor.hidden),
        "env": {k: _norm(v) for k, v in env.items()},
        "meta": meta or {},
        "actor": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def load_policy(path: Path | str) -> Policy:
    try:
        blob: dict[str, Any] = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same error to a user
        raise PolicyFileError(f"cannot read policy file {path}: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a MAC policy file (mac teacher, mac distill and mac up write them)")
    if blob.get("format_version") != FORMAT_VERSION:
        raise PolicyFileError(f"{path}: policy format {blob.get('format_version')}, expected {FORMAT_VERSION}")
    actor = Actor(int(blob["obs_dim"]), int(blob["act_dim"]), tuple(blob["hidden"]))
    actor.load_state_dict(blob["actor"])
    actor.requires_grad_(False).eval()
    return Policy(actor, blob["obs_mode"], dict(blob["env"]), dict(blob["meta"]))
