"""`mac bench-env`: env steps/s at a depth shape, with physics, controller and render time apart."""

from __future__ import annotations

import json
import time
from typing import Annotated

import numpy as np
import typer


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


def bench_env(
    steps: Annotated[int, typer.Option(help="Env steps timed per depth shape.", min=10)] = 300,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Env steps/s at the default depth shape and at the paper's 480 x 848, parts timed apart."""
    from rich.console import Console
    from rich.table import Table

    from common.sim.camera import DEFAULT_DEPTH_SHAPE, NATIVE_DEPTH_SHAPE

    rows = [measure_env(s, steps) for s in (DEFAULT_DEPTH_SHAPE, NATIVE_DEPTH_SHAPE)]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    table = Table(title="env step (ms per step, 20 Hz policy, 10 physics substeps)")
    for col in ("depth", "steps/s", "step", "physics", "controller", "render", "other"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            "x".join(map(str, r["depth_shape"])), f"{r['steps_per_s']:.0f}",
            *(f"{r[k]:.2f}" for k in ("step_ms", "physics_ms", "controller_ms", "render_ms", "other_ms")),
        )
    Console().print(table)
