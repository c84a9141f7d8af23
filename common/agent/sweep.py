"""Evaluation over variants of the task: the gap-width sweep (the co-design curve) and the robustness table.
Pure: no I/O. The caller says how to evaluate at one variant (a policy's `evaluate`, or `evaluate_scripted`):

    rows = [sweep_row(evaluate(act, lambda: make(gap_width=w), 100, seed, keep_trace=True), w, body_width_m(body))
            for w in SWEEP_WIDTHS]
    pooled = pool_rows([rows_seed0, rows_seed1, rows_seed2])          # per width: mean +- sd over seeds, pooled
    table = [robustness_row(c, evaluate(act, lambda: make(**c.env), 100, seed)) for c in CONDITIONS]

Every width (and every condition) flies the same scene seeds, seed .. seed + episodes - 1. A scene draws its gap
width first, and one number whatever the width, so along the sweep the scenes differ in the gap's width alone
and the differences along the curve are the width's (the same holds for the sensor conditions; a gap moved
sideways also moves the obstacles along the new route).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.agent.evaluate import EvalResult, wilson_interval, xi_profile
from common.config import STUDY_WIDTHS
from common.sim.env import HIT_KINDS
from common.sim.scene import SceneParams

SWEEP_WIDTHS = STUDY_WIDTHS  # m: from below the H width's slack to wider than the X drone (common.config)
# Bins of distance to the wall plane (m; > 0 before it) of the xi profile: from 2 m past the wall to 5.5 m before
# it (the start is 4.8-5.2 m before the wall), 0.25 m each.
PROFILE_EDGES = tuple(round(-2.0 + 0.25 * k, 2) for k in range(31))
ROBUSTNESS_GAP_M = 0.50  # the paper's gap: every robustness condition flies it but the width one


def slack_m(gap_width: float, body_width: float) -> float:
    """Lateral clearance per side (m) of a body `body_width` wide centred in a gap `gap_width` wide."""
    return (gap_width - body_width) / 2.0


def sweep_row(result: EvalResult, gap_width: float, body_width: float, edges=PROFILE_EDGES) -> dict:
    """One width of a sweep: the evaluation's summary with the width, the slack and the xi profile (the result
    needs its traces: `evaluate(..., keep_trace=True)`)."""
    if any(not e.trace for e in result.episodes):
        raise ValueError("sweep_row needs the episodes' traces: evaluate with keep_trace=True")
    return {"gap_width_m": float(gap_width), "slack_m": slack_m(gap_width, body_width), **result.summary(),
            "xi_profile": xi_profile(result.episodes, edges)}


def _mean_sd(xs) -> tuple[float | None, float | None]:
    xs = [float(x) for x in xs if x is not None]
    return (float(np.mean(xs)), float(np.std(xs))) if xs else (None, None)


def pool_rows(runs: list[list[dict]]) -> list[dict]:
    """Per width, the rows of several runs (seeds) of one body: mean and sd over the runs (`<key>_mean`,
    `<key>_sd`, runs without a value left out) and the pooled figures over all their episodes (success and its
    Wilson interval, collisions by kind, energy per success, the xi profile). Widths are those of the first run."""
    out = []
    for k, first in enumerate(runs[0] if runs else []):
        rows = [r[k] for r in runs]
        if any(r["gap_width_m"] != first["gap_width_m"] for r in rows):
            raise ValueError(f"runs swept other widths: {[r['gap_width_m'] for r in rows]}")
        n = sum(r["episodes"] for r in rows)
        succ = sum(round(r["success_rate"] * r["episodes"]) for r in rows)
        energy = sum(r["energy_j_mean"] * r["episodes"] for r in rows)
        row = {"gap_width_m": first["gap_width_m"], "slack_m": first["slack_m"], "runs": len(rows), "episodes": n,
               "success_rate": succ / n if n else 0.0, "success_ci95": list(wilson_interval(succ, n)),
               "success_per_run": [r["success_rate"] for r in rows],
               "energy_per_success_j": energy / succ if succ else None,
               "collisions_by_kind": {h: sum(r["collisions_by_kind"].get(h, 0) for r in rows) for h in HIT_KINDS}}
        for key in ("success_rate", "gap_pass_rate", "collision_rate", "energy_per_success_j", "energy_j_mean",
                    "mean_xi_at_wall", "xi_onset_distance_m", "time_squeezed_s"):
            row[f"{key}_mean"], row[f"{key}_sd"] = _mean_sd(r[key] for r in rows)
        row["xi_profile"] = pool_profiles([r["xi_profile"] for r in rows])
        out.append(row)
    return out


def pool_profiles(profiles: list[dict]) -> dict:
    """xi profiles of several evaluations over the same bins as one (each episode still counts once per bin)."""
    counts = np.sum([p["episodes"] for p in profiles], axis=0)
    sums = np.sum([[0.0 if m is None else m * c for m, c in zip(p["mean_xi"], p["episodes"], strict=True)]
                   for p in profiles], axis=0)
    return {"mean_xi": [float(s / c) if c else None for s, c in zip(sums, counts, strict=True)],
            "episodes": [int(c) for c in counts]}


@dataclass(frozen=True)
class Condition:
    """A robustness condition: its name, the env keyword arguments that make it, and whether only a policy that
    sees depth is affected (a state policy or the scripted pilot has no camera to corrupt)."""

    name: str
    env: dict = field(default_factory=dict)
    depth_only: bool = False


def _conditions() -> tuple[Condition, ...]:
    lateral = SceneParams().gap_lateral  # the training scenes' |y| range is [0, this]
    w = ROBUSTNESS_GAP_M
    return (
        Condition("clean", {"gap_width": w}),
        Condition("depth noise 0.02 m", {"gap_width": w, "depth_noise": 0.02}, depth_only=True),
        Condition("depth noise 0.05 m", {"gap_width": w, "depth_noise": 0.05}, depth_only=True),
        Condition("pixel dropout 1 %", {"gap_width": w, "pixel_dropout": 0.01}, depth_only=True),
        Condition(f"gap centre {lateral:.2f}-{lateral + 0.2:.2f} m off the axis (training: up to {lateral:.2f})",
                  {"gap_width": w, "gap_lateral": (lateral, lateral + 0.2)}),
        Condition("gap width 0.45-0.55 m", {"gap_width": (0.45, 0.55)}),
    )


CONDITIONS = _conditions()


def robustness_row(condition: Condition, result: EvalResult | None) -> dict:
    """One condition of the robustness table: its name and env, and the evaluation's summary (None: not
    applicable, as a depth fault for a policy without a camera)."""
    row = {"condition": condition.name, "env": {k: list(v) if isinstance(v, tuple) else v
                                                  for k, v in condition.env.items()}}
    if result is None:
        return {**row, "skipped": "the policy sees no depth"}
    return {**row, **result.summary()}
