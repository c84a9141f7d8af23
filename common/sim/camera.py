"""Forward-facing depth camera (RealSense-like) and a chase camera, both via mujoco.Renderer on EGL."""

from __future__ import annotations

import mujoco
import numpy as np

from common.sim.drone import DRONE_GEOM_GROUP
from common.sim.registration import DEFAULT_DEPTH_SHAPE, NATIVE_DEPTH_SHAPE  # noqa: F401 (re-exported)

# What a dropped pixel reads (normalised depth): the far value, as a pixel with no return reads after the clip.
DROPOUT_DEPTH = 1.0


def corrupt_depth(depth: np.ndarray, rng: np.random.Generator, noise_m: float, dropout: float,
                  max_range: float) -> np.ndarray:
    """Sensor faults on a normalised depth image, in place (and returned): Gaussian noise of standard deviation
    `noise_m` metres on every pixel, clipped back to [0, 1], then a fraction `dropout` of the pixels (each
    independently) set to DROPOUT_DEPTH. Pure but for `rng`'s draws: the same generator state, the same faults."""
    if noise_m > 0.0:
        noise = rng.standard_normal(depth.shape, dtype=np.float32)
        depth += noise * np.float32(noise_m / max_range)
        np.clip(depth, 0.0, 1.0, out=depth)
    if dropout > 0.0:
        depth[rng.random(depth.shape, dtype=np.float32) < dropout] = DROPOUT_DEPTH
    return depth


class DepthCamera:
    """Renders normalised depth in [0, 1] (distance / max_range, clipped) without the drone's own geoms."""

    def __init__(self, model: mujoco.MjModel, shape: tuple[int, int], max_range: float = 10.0,
                 camera: str = "depth"):
        h, w = shape
        self.shape = (int(h), int(w))
        self.max_range = float(max_range)
        self.camera = camera
        self._renderer = mujoco.Renderer(model, height=self.shape[0], width=self.shape[1])
        self._renderer.enable_depth_rendering()
        self._option = mujoco.MjvOption()
        self._option.geomgroup[DRONE_GEOM_GROUP] = 0
        self._option.sitegroup[:] = 0

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """Depth image (1, H, W) float32 in [0, 1]."""
        self._renderer.update_scene(data, camera=self.camera, scene_option=self._option)
        depth = self._renderer.render()
        out = np.empty((1, *self.shape), dtype=np.float32)
        np.multiply(depth, 1.0 / self.max_range, out=out[0], casting="unsafe")
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def close(self) -> None:
        self._renderer.close()


class ChaseCamera:
    """RGB frames from behind the drone, for videos (`render_mode="rgb_array"`)."""

    def __init__(self, model: mujoco.MjModel, shape: tuple[int, int] = (384, 640)):
        self._renderer = mujoco.Renderer(model, height=shape[0], width=shape[1])
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0
        self._option.geomgroup[DRONE_GEOM_GROUP] = 1  # hidden by MuJoCo's default option

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera="chase", scene_option=self._option)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
