"""Does a busy second core slow the bench's bare costs? Paired short windows, so that the machine's drift (tens of
per cent within minutes) falls on both sides alike.

Core 0 measures the bare env step + encode (images in batches of 64, as `benchmarks.figures.bare_env_and_encode`)
or the bare update (as `bare_learner_updates_per_s`) over WINDOW seconds while a neighbour process pinned to core 1
sits idle, runs an env loop (env step + encode in batches of 8) or runs bare updates; the three windows of a round
come in a random order, and every round measures both costs. Writes one JSON line per window.

    .venv/bin/python docs/bench-2026-12-23/ab/neighbour_pairs.py ROUNDS WINDOW OUT.jsonl
"""

import json
import multiprocessing as mp
import os
import random
import sys
import time

import numpy as np

MODES = ("idle", "env loop", "learner")


def _env(cfg):
    from benchmarks.figures import _encoded_env

    env, encoder = _encoded_env(cfg)
    env.reset(seed=0)
    return env, encoder


def _ddpg(cfg):
    import torch

    from benchmarks.figures import synthetic_batch
    from common.agent.learner import DDPG
    from common.agent.spec import OBS_DIM
    from common.agent.types import ACT_DIM

    torch.set_flush_denormal(True)
    return DDPG(OBS_DIM, ACT_DIM, cfg.agent, seed=0), synthetic_batch(64)


def env_steps(cfg, env, encoder, rng, n: int, batch: int) -> tuple[float, float, int]:
    """`n` env steps, their frames encoded in batches of `batch`: (env seconds, encode seconds, images)."""
    from common.agent.types import ACT_DIM

    env_s = enc_s = 0.0
    frames = []
    for _ in range(n):
        t0 = time.perf_counter()
        obs, _, term, trunc, _ = env.step(rng.normal(0.0, cfg.agent.noise_sigma, ACT_DIM).astype(np.float32))
        if term or trunc:
            obs, _ = env.reset()
        env_s += time.perf_counter() - t0
        frames.append(obs)
        if len(frames) == batch:
            t0 = time.perf_counter()
            encoder.policy_obs(frames)
            enc_s += time.perf_counter() - t0
            frames = []
    return env_s, enc_s, n - len(frames)


def neighbour(mode, ready):
    os.sched_setaffinity(0, {1})  # first: every thread made from here on inherits it
    import torch

    from common.config import load_config

    torch.set_num_threads(1)
    cfg = load_config(None)
    env, encoder = _env(cfg)
    ddpg, batch = _ddpg(cfg)
    rng = np.random.default_rng(1)
    ready.set()
    while mode.value >= 0:
        if mode.value == 1:
            env_steps(cfg, env, encoder, rng, 8, 8)
        elif mode.value == 2:
            for _ in range(4):
                ddpg.update(batch)
        else:
            time.sleep(0.001)


def main():
    os.sched_setaffinity(0, {0})
    import torch

    from common.config import load_config

    rounds, window, out = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    torch.set_num_threads(1)
    cfg = load_config(None)
    ctx = mp.get_context("spawn")
    mode, ready = ctx.Value("i", 0), ctx.Event()
    proc = ctx.Process(target=neighbour, args=(mode, ready), daemon=True)
    proc.start()
    ready.wait(120)
    env, encoder = _env(cfg)
    ddpg, batch = _ddpg(cfg)
    rng = np.random.default_rng(0)
    env_steps(cfg, env, encoder, rng, 128, 64)  # warm-up
    for _ in range(20):
        ddpg.update(batch)
    order = random.Random(0)
    try:
        for r in range(rounds):
            for what in ("env", "learner"):
                for m in order.sample(range(len(MODES)), len(MODES)):
                    mode.value = m
                    time.sleep(0.3)  # the neighbour at it
                    rec = {"round": r, "measured": what, "core_1": MODES[m]}
                    t_end = time.perf_counter() + window
                    if what == "env":
                        env_s = enc_s = 0.0
                        n = images = 0
                        while time.perf_counter() < t_end:
                            e, c, k = env_steps(cfg, env, encoder, rng, 64, 64)
                            env_s, enc_s, n, images = env_s + e, enc_s + c, n + 64, images + k
                        rec.update(env_step_ms=1e3 * env_s / n, encode_ms_per_image=1e3 * enc_s / images)
                    else:
                        n, t0 = 0, time.perf_counter()
                        while time.perf_counter() < t_end:
                            ddpg.update(batch)
                            n += 1
                        rec.update(update_ms=1e3 * (time.perf_counter() - t0) / n)
                    print(json.dumps(rec), flush=True)
                    with open(out, "a") as f:
                        f.write(json.dumps(rec) + "\n")
    finally:
        mode.value = -1
        proc.join(10)


if __name__ == "__main__":
    main()
