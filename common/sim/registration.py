"""Registers `mac/SqueezeDrone-v0` with Gymnasium (found through the `gymnasium.envs` entry point)."""

from gymnasium.envs.registration import register, registry

ENV_ID = "mac/SqueezeDrone-v0"
MAX_EPISODE_STEPS = 1000


def register_envs() -> None:
    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="common.sim.env:SqueezeDroneEnv", max_episode_steps=MAX_EPISODE_STEPS)
