"""`mac eval`: a policy file's deterministic actor on held-out scenes, normal start; a table or --json."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from common.config import EvalConfig
from common.sim.registration import ENV_ID, MAX_EPISODE_STEPS

log = logging.getLogger("mac.eval")
HELD_OUT = EvalConfig()  # the [eval] defaults: the tuning block's first scene, 30 episodes


def eval_cmd(
    policy: Annotated[str, typer.Option(help="A policy file (mac teacher writes them), or 'scripted' for the "
                                             "privileged scripted pilot (the ceiling, not a learned policy).")],
    morphology: Annotated[str | None, typer.Option(
        help="squeezable, fixed or fixed-h; default: the one the policy was trained on.")] = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes; scene k uses seed + k.",
                                          min=1)] = HELD_OUT.episodes,
    seed: Annotated[int, typer.Option(help="Seed of the first held-out scene (keep it out of training): "
                                           "900000 on is the tuning block, 2000000 on the test block.")
                 ] = HELD_OUT.seed,
    gap_width: Annotated[float, typer.Option(help="Gap width in metres (the paper: 0.50).")] = 0.5,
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
    to the wall plane where xi first exceeds 0.5, over the episodes where it does)."""
    from common.agent.evaluate import evaluate
    from common.nets.policy_file import PolicyFileError, load_policy

    summary_extra: dict = {}
    if policy == "scripted":
        morph = morphology or "squeezable"
        obs_mode, proprio, state_gap = "state", False, False
        summary_extra["policy"] = "scripted (privileged pilot)"
    else:
        try:
            pol = load_policy(policy)
        except PolicyFileError as exc:
            raise typer.BadParameter(str(exc), param_hint="--policy") from exc
        morph = morphology or pol.env.get("morphology", "squeezable")
        obs_mode, proprio = pol.obs_mode, bool(pol.env.get("proprio", False))
        state_gap = bool(pol.env.get("state_gap", False))
        kwargs = {"morphology": morph, "obs_mode": obs_mode, "proprio": proprio, "state_gap": state_gap}
        try:
            pol.check_env(kwargs)
        except PolicyFileError as exc:
            raise typer.BadParameter(str(exc), param_hint="--morphology") from exc
        summary_extra["policy"] = str(policy)
    make = _env_factory(morph, obs_mode, gap_width, max_steps, proprio=proprio, state_gap=state_gap)
    if policy == "scripted":
        result = _evaluate_scripted(make, episodes, seed, morph)
    else:
        result = evaluate(pol.act, make, episodes, seed, n_envs=envs)
    summary = {**result.summary(), "morphology": morph, "seed": seed, **summary_extra}
    if video is not None:
        _video(video, morph, obs_mode, gap_width, max_steps, seed, pol if policy != "scripted" else None, proprio,
               state_gap)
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


def _env_factory(morphology: str, obs_mode: str, gap_width: float, max_steps: int, render: bool = False,
                 proprio: bool = False, state_gap: bool = False):
    import gymnasium as gym

    def make():
        return gym.make(ENV_ID, morphology=morphology, obs_mode=obs_mode, gap_width=gap_width,
                        max_episode_steps=max_steps, render_mode="rgb_array" if render else None,
                        proprio=proprio and obs_mode == "depth", state_gap=state_gap and obs_mode == "state")
    return make


def _evaluate_scripted(make, episodes: int, seed: int, morphology: str):
    from common.agent.evaluate import evaluate
    from common.sim.scripted import ScriptedPilot

    envs: list = []

    def make_tracked():
        e = make()
        envs.append(e)
        return e

    def act(_obs):  # one env at a time, so the pilot reads that env's own state
        return np.stack([ScriptedPilot(envs[0].unwrapped, squeeze=morphology == "squeezable").act()])

    return evaluate(act, make_tracked, episodes, seed, n_envs=1)


def _video(path: Path, morphology, obs_mode, gap_width, max_steps, seed, pol, proprio: bool,
           state_gap: bool = False) -> None:
    from common.agent.evaluate import fly, write_video
    from common.sim.scripted import ScriptedPilot

    env = _env_factory(morphology, obs_mode, gap_width, max_steps, render=True, proprio=proprio,
                       state_gap=state_gap)()
    pilot = ScriptedPilot(env.unwrapped, squeeze=morphology == "squeezable") if pol is None else None

    def act(obs):  # the scripted pilot reads the env's own state
        return pilot.act() if pilot is not None else pol.act([obs])[0]

    flight = fly(env, act, seed, frame_every=2, max_steps=max_steps, options={"start": "normal"})
    env.close()
    write_video(path, flight.frames, shrink=2 if path.suffix == ".gif" else 1)
    log.info("wrote %s (%d frames)", path, len(flight.frames))
