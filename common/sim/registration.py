"""Registers `mac/SqueezeDrone-v0` with Gymnasium (found through the `gymnasium.envs` entry point).

The one home of the env's id, its morphologies, observation modes and depth shapes. Gymnasium is imported
only when registering, so reading these (or importing this module from the gymnasium hook) imports nothing.
"""

ENV_ID = "mac/SqueezeDrone-v0"
MORPHOLOGIES = ("squeezable", "fixed", "fixed-h")  # X-H squeezable, welded at X, welded at H
OBS_MODES = ("depth", "state")  # what the policy observes: VAE latent + xi, or the privileged state
MAX_EPISODE_STEPS = 1000
NATIVE_DEPTH_SHAPE = (480, 848)  # RealSense D435 depth stream, as in the paper
DEFAULT_DEPTH_SHAPE = (64, 112)  # same aspect ratio; render + encode stay under 5 ms on 2 CPU cores


def register_envs() -> None:
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="common.sim.env:SqueezeDroneEnv", max_episode_steps=MAX_EPISODE_STEPS)
