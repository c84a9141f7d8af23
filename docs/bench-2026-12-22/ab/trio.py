"""CPU time (not wall) an env step + encode, alone, two at once (one a core), and three busy processes on two cores
(two env loops and the bare learner), in turns: what time-slicing costs."""

import json
import multiprocessing as mp
import sys
import time

import numpy as np


def env_loop(steps, q):
    import torch

    torch.set_num_threads(1)
    from benchmarks.figures import ACT_DIM, _encoded_env
    from common.config import load_config

    cfg = load_config(None)
    env, enc = _encoded_env(cfg)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        env.step(np.zeros(ACT_DIM, np.float32))
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(rng.normal(0, 0.2, ACT_DIM).astype(np.float32))
        enc.policy_obs([obs] * 4)
        if term or trunc:
            obs, _ = env.reset()
    q.put(("env", 1e3 * (time.process_time() - c0) / steps, 1e3 * (time.perf_counter() - t0) / steps))


def learner_loop(seconds, q):
    from benchmarks.figures import bare_learner_updates_per_s
    from common.config import load_config

    cfg = load_config(None)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        bare_learner_updates_per_s(cfg, 300)
    q.put(("learner", 0, 0))


def run(kinds, steps=600):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [
        ctx.Process(target=env_loop if k == "env" else learner_loop, args=(steps if k == "env" else 25, q))
        for k in kinds
    ]
    for p in ps:
        p.start()
    out = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return [o for o in out if o[0] == "env"]


if __name__ == "__main__":
    for r in range(int(sys.argv[1])):
        for kinds in (["env"], ["env", "env"], ["env", "env", "learner"]):
            print(
                json.dumps({"round": r, "procs": kinds, "env_cpu_ms_wall_ms": [o[1:] for o in run(kinds)]}), flush=True
            )
