"""Env steps/s at a depth shape, with physics, controller and render time apart (`mac bench-env` prints it)."""

from __future__ import annotations

import time

import numpy as np


def measure_env(depth_shape: tuple[int, int], steps: int, seed: int = 0) -> dict:
    """Time full env steps and their parts (per env step, in ms) on a scripted flight."""
    import mujoco

    from common.sim.env import SqueezeDroneEnv
    from common.sim.scripted import ScriptedPilot

    env = SqueezeDroneEnv(depth_shape=depth_shape)
    pilot = ScriptedPilot(env)
    env.reset(seed=seed)
    for _ in range(5):  # warm the renderer
        env.step(pilot.act())
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, _, _ = env.step(pilot.act())
        if term:
            env.reset()
    step_s = (time.perf_counter() - t0) / steps
    d, m = env.data, env.model
    t0 = time.perf_counter()
    for _ in range(steps):
        env.render_depth()
    render_s = (time.perf_counter() - t0) / steps
    rot = env.rotation
    cmd = np.array([1.0, 0.0, 0.0, 0.0])
    calls = env.n_substeps // env.control_every
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(calls):
            env.controller.compute(cmd, d.qvel[0:3], rot, d.qvel[3:6], env.rotor_xy(), 0.01)
    control_s = (time.perf_counter() - t0) / steps
    saved = (d.qpos.copy(), d.qvel.copy(), d.act.copy())
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
        d.qpos[:], d.qvel[:], d.act[:] = saved
    physics_s = (time.perf_counter() - t0) / steps
    env.close()
    return {
        "depth_shape": list(depth_shape),
        "steps_per_s": 1.0 / step_s,
        "step_ms": 1e3 * step_s,
        "physics_ms": 1e3 * physics_s,
        "controller_ms": 1e3 * control_s,
        "render_ms": 1e3 * render_s,
        "other_ms": 1e3 * (step_s - physics_s - control_s - render_s),
    }
