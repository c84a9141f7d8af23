"""`mac sweep` (a policy at several gap widths: the co-design curve's points) and `mac robustness` (a policy under
sensor faults and scenes beyond its training range, one table). Envs as `mac eval` builds them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from common.config import STUDY_SEEDS, STUDY_WIDTHS, EvalConfig
from common.sim.registration import MAX_EPISODE_STEPS
from mac.eval_cmd import env_factory, load_target

N_ENVS = EvalConfig().n_envs
POLICY_HELP = "A policy file, or 'scripted' for the privileged scripted pilot (the ceiling)."
MORPH_HELP = "squeezable, fixed or fixed-h; default: the one the policy was trained on."
SEED_HELP = f"Seed of the first scene; every width (condition) flies the same scenes. {STUDY_SEEDS}: the study's block."


def parse_widths(text: str) -> tuple[float, ...]:
    """"0.28,0.32,..." as distinct positive widths in metres; a usage error otherwise."""
    try:
        widths = tuple(float(w) for w in text.split(",") if w.strip())
    except ValueError:
        widths = ()
    if not widths or any(w <= 0 for w in widths) or len(set(widths)) != len(widths):
        raise typer.BadParameter(f"expected distinct gap widths in metres, comma separated (0.28,0.5), got {text!r}",
                                 param_hint="--widths")
    return widths


def sweep(
    policy: Annotated[str, typer.Option(help=POLICY_HELP)],
    morphology: Annotated[str | None, typer.Option(help=MORPH_HELP)] = None,
    widths: Annotated[str, typer.Option(help="Gap widths in metres, comma separated.")
                      ] = ",".join(f"{w:.2f}" for w in STUDY_WIDTHS),
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Scenes per width.", min=1)] = 100,
    seed: Annotated[int, typer.Option(help=SEED_HELP)] = STUDY_SEEDS,
    max_steps: Annotated[int, typer.Option(help="Time limit per episode, in policy steps.",
                                           min=1)] = MAX_EPISODE_STEPS,
    envs: Annotated[int, typer.Option(help="Envs stepped together (batched inference).", min=1)] = N_ENVS,
    out: Annotated[Path | None, typer.Option(help="Write the sweep here as JSON.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the sweep as one JSON object.")] = False,
) -> None:
    """Fly a policy at each gap width: success, gap passes, collisions by kind, energy per success, xi at the wall,
    xi onset, the slack per side and a profile of mean xi against distance to the wall (JSON)."""
    from common.agent.evaluate import evaluate, evaluate_scripted
    from common.agent.sweep import PROFILE_EDGES, sweep_row
    from common.sim.env import body_width_m

    target = load_target(policy, morphology)
    body = target.morphology
    rows = []
    for w in parse_widths(widths):
        make = env_factory(body, target.obs_mode, w, max_steps, proprio=target.proprio, state_gap=target.state_gap)
        res = (evaluate_scripted(make, episodes, seed, keep_trace=True) if target.policy is None
               else evaluate(target.policy.act, make, episodes, seed, n_envs=envs, keep_trace=True))
        rows.append(sweep_row(res, w, body_width_m(body)))
    result = {"policy": target.label, "morphology": body, "body_width_m": body_width_m(body), "seed": seed,
              "episodes": episodes, "max_steps": max_steps, "profile_edges_m": list(PROFILE_EDGES), "rows": rows}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))
    if as_json:
        typer.echo(json.dumps(result))
        return
    typer.echo(f"{target.label} on {body} (narrowest width {result['body_width_m']:.3f} m), {episodes} scenes "
               f"from seed {seed} at each width")
    typer.echo("  gap (m)  slack (m)  success (95 %)     gaps  collisions  energy/success  xi at wall  xi onset")
    for r in rows:
        lo, hi = r["success_ci95"]
        e, xi, on = r["energy_per_success_j"], r["mean_xi_at_wall"], r["xi_onset_distance_m"]
        typer.echo(f"  {r['gap_width_m']:7.2f}  {r['slack_m']:+9.3f}  {r['success_rate']:.2f} ({lo:.2f}-{hi:.2f})"
                   f"  {r['gap_pass_rate']:5.2f}  {r['collision_rate']:10.2f}  "
                   f"{'-' if e is None else f'{e:.0f} J':>14}  {'-' if xi is None else f'{xi:.2f}':>10}  "
                   f"{'-' if on is None else f'{on:.2f} m':>8}")


def robustness(
    policy: Annotated[str, typer.Option(help=POLICY_HELP)],
    morphology: Annotated[str | None, typer.Option(help=MORPH_HELP)] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Scenes per condition.", min=1)] = 100,
    seed: Annotated[int, typer.Option(help=SEED_HELP)] = STUDY_SEEDS,
    max_steps: Annotated[int, typer.Option(help="Time limit per episode, in policy steps.",
                                           min=1)] = MAX_EPISODE_STEPS,
    envs: Annotated[int, typer.Option(help="Envs stepped together (batched inference).", min=1)] = N_ENVS,
    out: Annotated[Path | None, typer.Option(help="Folder for robustness.json and robustness.md.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the rows as JSON instead of the table.")] = False,
) -> None:
    """A policy without retraining under: clean, depth noise 0.02 and 0.05 m, 1 % pixel dropout, gaps beyond the
    training scenes' lateral range, gap widths 0.45-0.55 m (all at the paper's 0.50 m gap but the last). Depth
    faults are n/a for a policy that sees the privileged state (and for the scripted pilot)."""
    from common.agent.evaluate import evaluate, evaluate_scripted
    from common.agent.sweep import CONDITIONS, robustness_row
    from common.local.experiment.study_report import robustness_markdown

    target = load_target(policy, morphology)
    rows = []
    for cond in CONDITIONS:
        if cond.depth_only and target.obs_mode != "depth":
            rows.append(robustness_row(cond, None))
            continue
        task = dict(cond.env)
        make = env_factory(target.morphology, target.obs_mode, task.pop("gap_width"), max_steps,
                            proprio=target.proprio, state_gap=target.state_gap, **task)
        res = (evaluate_scripted(make, episodes, seed) if target.policy is None
               else evaluate(target.policy.act, make, episodes, seed, n_envs=envs))
        rows.append(robustness_row(cond, res))
    entry = {"label": f"{target.label} ({target.morphology})", "policy": target.label, "body": target.morphology,
             "episodes": episodes, "scene_seed": seed, "max_steps": max_steps, "conditions": rows}
    table = robustness_markdown([entry])
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "robustness.json").write_text(json.dumps([entry], indent=1))
        (out / "robustness.md").write_text(f"{episodes} scenes per condition from seed {seed}; success (95 % "
                                           f"interval):\n\n{table}\n")
    typer.echo(json.dumps(entry) if as_json else table)
