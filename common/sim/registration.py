"""Registers `mac/SqueezeDrone-v0` with Gymnasium (found through the `gymnasium.envs` entry point).

`ENV_ID` is the one home of the env's id; gymnasium is imported only when registering, so reading the id
(or importing this module from the gymnasium import hook) never imports it half-way.
"""

ENV_ID = "mac/SqueezeDrone-v0"
MAX_EPISODE_STEPS = 1000


def register_envs() -> None:
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="common.sim.env:SqueezeDroneEnv", max_episode_steps=MAX_EPISODE_STEPS)
