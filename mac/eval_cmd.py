"""`mac eval`: a policy file's deterministic actor on held-out scenes, normal start; a table or --json."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from common.config import FRESH_SEEDS, STUDY_SEEDS, TEST_SEEDS, TUNING_SEEDS, EvalConfig
from common.sim.registration import ENV_ID, MAX_EPISODE_STEPS
from common.sim.scene import SceneParams

if TYPE_CHECKING:
    from common.nets.policy_file import Policy

log = logging.getLogger("mac.eval")
HELD_OUT = EvalConfig()  # the [eval] defaults: the tuning block's first scene, 30 episodes
SEED_HELP = (f"Seed of the first held-out scene (keep it out of training): {TUNING_SEEDS} on is the tuning block, "
             f"{TEST_SEEDS} on the test block, {STUDY_SEEDS} on the co-design study's, {FRESH_SEEDS} on the committed "
             "policies' fresh block.")
_SCENE = SceneParams()  # the training scenes' ranges


def eval_cmd(
    policy: Annotated[str, typer.Option(help="A policy file (mac teacher writes them), or 'scripted' for the "
                                             "privileged scripted pilot (the ceiling, not a learned policy).")],
    morphology: Annotated[str | None, typer.Option(
        help="squeezable, fixed or fixed-h; default: the one the policy was trained on.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes; scene k uses seed + k.",
                                          min=1)] = HELD_OUT.episodes,
    seed: Annotated[int, typer.Option(help=SEED_HELP)] = HELD_OUT.seed,
    gap_width: Annotated[str, typer.Option(help="Gap width in metres (the paper: 0.50), or a range MIN,MAX drawn "
                                                "per scene, e.g. 0.45,0.55.")] = "0.5",
    gap_lateral: Annotated[str | None, typer.Option(
        help=f"Gap centre |y| in metres: a maximum, or MIN,MAX to put every gap there ({_SCENE.gap_lateral:g},"
             f"{_SCENE.gap_lateral + 0.2:.1f} lies beyond the training scenes' {_SCENE.gap_lateral:g}); default: the "
             "training range.")] = None,
    gap_z: Annotated[str | None, typer.Option(
        help=f"Gap centre height in metres, or a range MIN,MAX (training: {_SCENE.gap_z[0]:g},{_SCENE.gap_z[1]:g})."
    )] = None,
    depth_noise: Annotated[float, typer.Option(
        help="Gaussian noise on every depth pixel, standard deviation in metres (e.g. 0.02-0.05); depth policies "
             "only. Seeded per scene: the same seed, the same noise.", min=0.0)] = 0.0,
    pixel_dropout: Annotated[float, typer.Option(
        help="Fraction of depth pixels read as far (no return), e.g. 0.01; depth policies only. Seeded per scene.",
        min=0.0, max=0.99)] = 0.0,
    max_steps: Annotated[int, typer.Option(help="Time limit per episode, in policy steps.",
                                           min=1)] = MAX_EPISODE_STEPS,
    envs: Annotated[int, typer.Option(help="Envs stepped together (batched inference).", min=1)] = HELD_OUT.n_envs,
    video: Annotated[Path | None, typer.Option(help="Write a chase-camera mp4/gif of the first episode.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
) -> None:
    """Evaluate a policy: success, gap passage, collisions by kind, timeouts, return, xi at the wall, energy.

    --json adds energy_j_mean (rotor energy per episode, J), energy_per_success_j (all episodes' energy over the
    successes; null without one), time_squeezed_s (mean time with xi > 0.5 per episode), mean_xi_at_wall (xi when
    the centre of mass crosses the wall plane, over the episodes that reach it) and xi_onset_distance_m (distance
    to the wall plane where xi first exceeds 0.5, over the episodes where it does).

    --gap-width MIN,MAX, --gap-lateral, --gap-z, --depth-noise and --pixel-dropout test a policy beyond its
    training scenes without retraining (defaults: the training scenes, no sensor faults)."""
    from common.agent.evaluate import evaluate, evaluate_scripted

    target = load_target(policy, morphology)
    morph, obs_mode, pol = target.morphology, target.obs_mode, target.policy
    task = task_kwargs(gap_width, gap_lateral, gap_z, depth_noise, pixel_dropout, obs_mode)
    summary_extra = {"policy": target.label, **({"env": dict(task)} if set(task) != {"gap_width"} else {})}
    make = env_factory(morph, obs_mode, task.pop("gap_width"), max_steps, proprio=target.proprio,
                        state_gap=target.state_gap, **task)
    if pol is None:
        result = evaluate_scripted(make, episodes, seed, squeeze=morph == "squeezable")
    else:
        result = evaluate(pol.act, make, episodes, seed, n_envs=envs)
    summary = {**result.summary(), "morphology": morph, "seed": seed, **summary_extra}
    if video is not None:
        _video(video, make, seed, pol, max_steps)
        summary["video"] = str(video)
    if as_json:
        typer.echo(json.dumps(summary))
        return
    lo, hi = summary["success_ci95"]
    typer.echo(f"{summary['policy']} on {morph}, {episodes} held-out scenes from seed {seed}")
    typer.echo(f"  success        {summary['success_rate']:.2f}  (95 % interval {lo:.2f}-{hi:.2f})")
    typer.echo(f"  gap passed     {summary['gap_pass_rate']:.2f}")
    typer.echo(f"  collisions     {summary['collision_rate']:.2f}  {summary['collisions_by_kind']}")
    typer.echo(f"  left hallway   {summary['out_of_bounds_rate']:.2f}")
    typer.echo(f"  timeouts       {summary['timeout_rate']:.2f}")
    typer.echo(f"  mean return    {summary['mean_return']:.1f}")
    xi = summary["mean_xi_at_wall"]
    typer.echo(f"  xi at the wall {'-' if xi is None else f'{xi:.2f}'}")
    onset = summary["xi_onset_distance_m"]
    typer.echo(f"  squeeze onset  {'-' if onset is None else f'{onset:.2f} m before the wall'}")
    typer.echo(f"  energy         {summary['energy_j_mean']:.0f} J per episode, "
               f"squeezed {summary['time_squeezed_s']:.2f} s")


@dataclass(frozen=True)
class EvalTarget:
    """What `--policy` names: a policy file (`policy`) or the scripted pilot (`policy` None), the body it flies
    and the env input it needs."""

    policy: Policy | None
    label: str
    morphology: str
    obs_mode: str
    proprio: bool = False
    state_gap: bool = False


def load_target(policy: str, morphology: str | None) -> EvalTarget:
    """`--policy` and `--morphology` as an EvalTarget; a usage error for an unreadable file or a mismatched body."""
    from common.nets.policy_file import PolicyFileError, load_policy

    if policy == "scripted":
        return EvalTarget(None, "scripted (privileged pilot)", morphology or "squeezable", "state")
    try:
        pol = load_policy(policy)
    except PolicyFileError as exc:
        raise typer.BadParameter(str(exc), param_hint="--policy") from exc
    morph = morphology or pol.env.get("morphology", "squeezable")
    proprio, state_gap = bool(pol.env.get("proprio", False)), bool(pol.env.get("state_gap", False))
    try:
        pol.check_env({"morphology": morph, "obs_mode": pol.obs_mode, "proprio": proprio, "state_gap": state_gap})
    except PolicyFileError as exc:
        raise typer.BadParameter(str(exc), param_hint="--morphology") from exc
    return EvalTarget(pol, str(policy), morph, pol.obs_mode, proprio, state_gap)


def parse_size(text: str, option: str) -> float | tuple[float, float]:
    """A size in metres ("0.5") or a range ("0.45,0.55") as the env takes it; a usage error otherwise."""
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        return parts[0]
    if len(parts) == 2 and parts[0] <= parts[1]:
        return (parts[0], parts[1])
    raise typer.BadParameter(f"expected metres (0.5) or a range MIN,MAX (0.45,0.55), got {text!r}", param_hint=option)


def task_kwargs(gap_width: str, gap_lateral: str | None, gap_z: str | None, depth_noise: float,
                pixel_dropout: float, obs_mode: str) -> dict:
    """The env keyword arguments of the scene and sensor options (only those set, but the gap width)."""
    if obs_mode == "state" and (depth_noise or pixel_dropout):
        raise typer.BadParameter("--depth-noise and --pixel-dropout corrupt the depth image, and this policy (or "
                                 "the scripted pilot) sees the privileged state: leave them at 0",
                                 param_hint="--depth-noise")
    out: dict = {"gap_width": parse_size(gap_width, "--gap-width")}
    if gap_lateral is not None:
        out["gap_lateral"] = parse_size(gap_lateral, "--gap-lateral")
    if gap_z is not None:
        out["gap_z"] = parse_size(gap_z, "--gap-z")
    if depth_noise:
        out["depth_noise"] = depth_noise
    if pixel_dropout:
        out["pixel_dropout"] = pixel_dropout
    return out


def env_factory(morphology: str, obs_mode: str, gap_width, max_steps: int, render: bool = False,
                 proprio: bool = False, state_gap: bool = False, **task):
    """A factory of eval envs; `task`: more env keyword arguments (gap position, sensor faults)."""
    import gymnasium as gym

    def make(render: bool = render):
        try:
            return gym.make(ENV_ID, morphology=morphology, obs_mode=obs_mode, gap_width=gap_width,
                            max_episode_steps=max_steps, render_mode="rgb_array" if render else None,
                            proprio=proprio and obs_mode == "depth", state_gap=state_gap and obs_mode == "state",
                            **task)
        except ValueError as exc:  # a scene option out of the hallway's bounds
            raise typer.BadParameter(str(exc)) from exc
    return make


def _video(path: Path, make, seed, pol, max_steps: int) -> None:
    from common.agent.evaluate import fly, write_video
    from common.sim.scripted import ScriptedPilot

    env = make(render=True)
    pilot = ScriptedPilot.for_env(env) if pol is None else None

    def act(obs):  # the scripted pilot reads the env's own state
        return pilot.act() if pilot is not None else pol.act([obs])[0]

    flight = fly(env, act, seed, frame_every=2, max_steps=max_steps, options={"start": "normal"})
    env.close()
    write_video(path, flight.frames, shrink=2 if path.suffix == ".gif" else 1)
    log.info("wrote %s (%d frames)", path, len(flight.frames))
