"""`mac bench-env`: env steps/s at a depth shape, with physics, controller and render time apart."""

from __future__ import annotations

import json
from typing import Annotated

import typer


def bench_env(
    steps: Annotated[int, typer.Option(help="Env steps timed per depth shape.", min=10)] = 300,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Env steps/s at the default depth shape and at the paper's 480 x 848, parts timed apart."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks.env import measure_env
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
