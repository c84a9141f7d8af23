"""`mac sim`: fly episodes of the env with a scripted or random policy and report each outcome."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

log = logging.getLogger("mac.sim")


def sim(
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes to fly.", min=1)] = 3,
    morphology: Annotated[str, typer.Option(help="Drone morphology: squeezable or fixed.")] = "squeezable",
    policy: Annotated[str, typer.Option(help="scripted (privileged pilot that knows the gap) or random.")] = "scripted",
    seed: Annotated[int, typer.Option(help="Seed of the first episode; episode k uses seed + k.")] = 0,
    gap_width: Annotated[float, typer.Option(help="Gap width in metres (the paper: 0.50).")] = 0.5,
    video: Annotated[Path | None, typer.Option(help="Write a chase-camera video of all episodes (mp4).")] = None,
) -> None:
    """Fly episodes and print each one's outcome (steps, return, success, gap passage, collision)."""
    import gymnasium as gym

    from common.agent.evaluate import fly, write_video
    from common.sim.registration import ENV_ID
    from common.sim.scripted import ScriptedPilot

    if policy not in ("scripted", "random"):
        raise typer.BadParameter(f"--policy must be scripted or random, got {policy!r}")
    env = gym.make(
        ENV_ID, morphology=morphology, gap_width=gap_width,
        render_mode="rgb_array" if video else None,
    )
    pilot = ScriptedPilot.for_env(env)
    rng = np.random.default_rng(seed)

    def act(obs):
        return pilot.act(obs) if policy == "scripted" else rng.uniform(-1, 1, 5).astype(np.float32)

    frames: list[np.ndarray] = []
    successes = 0
    for k in range(episodes):
        flight = fly(env, act, seed + k, frame_every=2 if video else 0)
        frames += flight.frames
        info = flight.info
        successes += int(info["is_success"])
        outcome = "success" if info["is_success"] else "collision" if info["collision"] else (
            "left hallway" if info["out_of_bounds"] else "time limit")
        typer.echo(
            f"episode {k}: {outcome:12s} steps={flight.steps:4d} return={flight.ret:8.2f} "
            f"gap_passed={info['gap_passed']} xi={info['xi']:.2f} "
            f"distance_to_person={info['distance_to_person']:.2f} m"
        )
    typer.echo(f"{successes}/{episodes} episodes reached the person ({morphology}, {policy} policy)")
    env.close()
    if video and frames:
        write_video(video, frames)
        log.info("wrote %s (%d frames)", video, len(frames))
