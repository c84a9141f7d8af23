"""Held-out evaluation of a deterministic policy on the normal start, batched over envs. Pure: no I/O.

    result = evaluate(act, make_env, episodes=30, seed=12345, n_envs=8)
    result.summary()  # {"episodes", "success_rate", "success_ci95", "gap_pass_rate", ..., "energy_j_mean", ...}
    scripted = evaluate_scripted(make_env, episodes=30, seed=12345, squeeze=True)  # the privileged pilot
    xi_profile(result.episodes, edges)  # mean xi against distance to the wall (needs keep_trace=True)

`act(obs_list) -> (n, 5) actions` sees the raw observations of the envs still flying;
`make_env()` builds one env (with its TimeLimit). Episode i always uses scene seed `seed + i`,
so a result does not depend on `n_envs`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.sim.env import HIT_KINDS, SQUEEZED_XI


@dataclass
class Episode:
    seed: int
    ret: float
    steps: int
    outcome: str  # "success" | "collision" | "out_of_bounds" | "timeout"
    gap_passed: bool
    hit: str | None
    xi_at_wall: float | None  # normalised xi when the centre of mass crossed the wall plane
    trace: list[tuple[float, float]] = field(default_factory=list)  # (distance to wall, xi) per step
    energy_j: float = 0.0  # rotor energy over the episode (the env's `energy_j`)
    time_squeezed_s: float = 0.0  # time with normalised xi above SQUEEZED_XI (the env's `time_squeezed_s`)
    xi_onset_distance_m: float | None = None  # distance to the wall plane at the first step with xi > SQUEEZED_XI


@dataclass
class EvalResult:
    episodes: list[Episode]

    def summary(self) -> dict:
        n = len(self.episodes)
        eps = self.episodes
        succ = sum(e.outcome == "success" for e in eps)
        lo, hi = wilson_interval(succ, n)
        xi_wall = [e.xi_at_wall for e in eps if e.xi_at_wall is not None]
        onset = [e.xi_onset_distance_m for e in eps if e.xi_onset_distance_m is not None]
        energy = sum(e.energy_j for e in eps)
        return {
            "episodes": n,
            "success_rate": succ / n if n else 0.0,
            "success_ci95": [lo, hi],
            "gap_pass_rate": sum(e.gap_passed for e in eps) / n if n else 0.0,
            "collision_rate": sum(e.outcome == "collision" for e in eps) / n if n else 0.0,
            "out_of_bounds_rate": sum(e.outcome == "out_of_bounds" for e in eps) / n if n else 0.0,
            "timeout_rate": sum(e.outcome == "timeout" for e in eps) / n if n else 0.0,
            "collisions_by_kind": {k: sum(e.hit == k for e in eps) for k in HIT_KINDS},
            "mean_return": float(np.mean([e.ret for e in eps])) if n else 0.0,
            "mean_steps": float(np.mean([e.steps for e in eps])) if n else 0.0,
            "mean_xi_at_wall": float(np.mean(xi_wall)) if xi_wall else None,
            # energy: mean per episode, and all episodes' energy over the successes (what one success costs)
            "energy_j_mean": energy / n if n else 0.0,
            "energy_per_success_j": energy / succ if succ else None,
            "time_squeezed_s": float(np.mean([e.time_squeezed_s for e in eps])) if n else 0.0,
            "xi_onset_distance_m": float(np.mean(onset)) if onset else None,
        }


def better(new: dict, old: dict | None) -> bool:
    """Whether evaluation figures `new` beat `old` (None: nothing yet): higher success, then on equal success more
    gap passes, then a higher mean return. Equal on all three is not better (the first such weights stay)."""
    if old is None:
        return True
    key = ("success_rate", "gap_pass_rate", "mean_return")
    return tuple(float(new[k]) for k in key) > tuple(float(old[k]) for k in key)


def best_of(records) -> dict | None:
    """The first of the best evaluations in `records` by `better` (None when there are none)."""
    best = None
    for r in records:
        if better(r, best):
            best = r
    return best


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval for a success rate k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def evaluate(act: Callable[[list], np.ndarray], make_env: Callable[[], object], episodes: int, seed: int,
             n_envs: int = 8, keep_trace: bool = False) -> EvalResult:
    """Run `episodes` episodes (normal start, scene seeds seed .. seed + episodes - 1)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    envs = [make_env() for _ in range(min(n_envs, episodes))]
    next_ep = 0
    slots: list[dict | None] = [None] * len(envs)
    obs: list = [None] * len(envs)
    done: list[Episode] = []

    def start(i: int) -> None:
        nonlocal next_ep
        if next_ep >= episodes:
            slots[i] = None
            return
        s = seed + next_ep
        next_ep += 1
        obs[i], _ = envs[i].reset(seed=s, options={"start": "normal"})
        slots[i] = {"seed": s, "ret": 0.0, "steps": 0, "xi_at_wall": None, "onset": None, "trace": []}

    for i in range(len(envs)):
        start(i)
    while any(s is not None for s in slots):
        live = [i for i, s in enumerate(slots) if s is not None]
        actions = act([obs[i] for i in live])
        for j, i in enumerate(live):
            o, r, term, trunc, info = envs[i].step(actions[j])
            s = slots[i]
            s["ret"] += r
            s["steps"] += 1
            if keep_trace:
                s["trace"].append((info["distance_to_wall"], info["xi"]))
            if s["xi_at_wall"] is None and info["distance_to_wall"] <= 0.0:
                s["xi_at_wall"] = info["xi"]
            if s["onset"] is None and info["xi"] > SQUEEZED_XI:
                s["onset"] = info["distance_to_wall"]
            obs[i] = o
            if term or trunc:
                outcome = info["outcome"] or "timeout"
                done.append(Episode(s["seed"], s["ret"], s["steps"], outcome, info["gap_passed"], info["hit"],
                                    s["xi_at_wall"], s["trace"], info["energy_j"], info["time_squeezed_s"],
                                    s["onset"]))
                start(i)
    for env in envs:
        env.close()
    done.sort(key=lambda e: e.seed)
    return EvalResult(done)


def evaluate_scripted(make_env: Callable[[], object], episodes: int, seed: int, squeeze: bool = True,
                      keep_trace: bool = False) -> EvalResult:
    """`evaluate` with the privileged scripted pilot (`common.sim.scripted.ScriptedPilot`, squeezing before the
    wall when `squeeze`) in place of a policy: one env at a time, since the pilot reads that env's own state. A
    welded body ignores the squeeze action, so the default is every body's ceiling."""
    from common.sim.scripted import ScriptedPilot

    pilots: list[ScriptedPilot] = []  # the one env's pilot, made with it (it reads the env, keeps no state)

    def make_tracked():
        env = make_env()
        pilots.append(ScriptedPilot(env.unwrapped, squeeze=squeeze))
        return env

    def act(_obs):
        return np.stack([pilots[0].act()])

    return evaluate(act, make_tracked, episodes, seed, n_envs=1, keep_trace=keep_trace)


def xi_profile(episodes: list[Episode], edges) -> dict:
    """Mean normalised xi against distance to the wall plane, from the episodes' traces (`keep_trace=True`): for
    each bin [edges[k], edges[k + 1]) of distance (m, ascending; > 0 before the wall) the mean over the episodes
    that flew through it of each one's mean xi there (every episode counts once per bin), and how many did
    (`episodes`); None where none did."""
    edges = np.asarray(edges, dtype=float)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"edges: at least two ascending distances, got {edges.tolist()}")
    total, count = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1, dtype=int)
    for e in episodes:
        if not e.trace:
            continue
        dist, xi = np.asarray(e.trace, dtype=float).T
        k = np.searchsorted(edges, dist, side="right") - 1
        inside = (k >= 0) & (k < len(total))
        sums = np.bincount(k[inside], weights=xi[inside], minlength=len(total))
        steps = np.bincount(k[inside], minlength=len(total))
        flown = steps > 0
        total[flown] += sums[flown] / steps[flown]
        count[flown] += 1
    mean = [float(t / c) if c else None for t, c in zip(total, count, strict=True)]
    return {"mean_xi": mean, "episodes": count.tolist()}


@dataclass
class Flight:
    """One recorded episode: its last info, return, steps and chase-camera frames (every `frame_every`-th)."""

    info: dict
    ret: float
    steps: int
    frames: list = field(default_factory=list)


def fly(env, act: Callable[[object], np.ndarray], seed: int, frame_every: int = 1, max_steps: int | None = None,
        options: dict | None = None) -> Flight:
    """Fly one episode of `env` with `act(obs) -> action` (a render_mode="rgb_array" env when frames are
    wanted; frame_every 0 records none). Stops at termination, truncation or `max_steps`."""
    obs, info = env.reset(seed=seed, options=options)
    frames = [env.render()] if frame_every else []
    ret, steps = 0.0, 0
    while max_steps is None or steps < max_steps:
        obs, reward, term, trunc, info = env.step(act(obs))
        ret += float(reward)
        steps += 1
        if frame_every and steps % frame_every == 0:
            frames.append(env.render())
        if term or trunc:
            break
    return Flight(info, ret, steps, frames)


def write_video(path, frames: list, fps: float = 10.0, shrink: int = 1) -> None:
    """An mp4 (or a looping .gif) of RGB frames, each shrunk by `shrink` in both directions."""
    import imageio.v2 as imageio

    frames = [f[::shrink, ::shrink] for f in frames] if shrink > 1 else frames
    if str(path).endswith(".gif"):
        imageio.mimwrite(path, frames, duration=1.0 / fps, loop=0)
    else:
        imageio.mimwrite(path, frames, fps=fps)
