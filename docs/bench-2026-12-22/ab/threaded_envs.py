"""Envs stepped on two threads of one process (each env, with its renderer's EGL context, made in its own thread)
against one thread alone: how much of an env step and its encoding runs without the GIL.

    .venv/bin/python docs/bench-2026-12-22/ab/threaded_envs.py
"""

import threading
import time

import numpy as np
import torch

from benchmarks.figures import ACT_DIM, _encoded_env
from common.config import load_config

torch.set_num_threads(1)
cfg = load_config(None)


def worker(k, n, enc, out, ready, go):
    env, encoder = _encoded_env(cfg)  # the renderer's EGL context belongs to the thread that made it
    env.reset(seed=k)
    rng = np.random.default_rng(k)
    for _ in range(10):
        env.step(np.zeros(ACT_DIM, np.float32))
    ready.wait()
    go.wait()
    for _ in range(2):
        t0 = time.perf_counter()
        for _ in range(n):
            obs, _, term, trunc, _ = env.step(rng.normal(0, 0.2, ACT_DIM).astype(np.float32))
            if enc:
                encoder.policy_obs([obs] * 4)
            if term or trunc:
                env.reset()
        out.setdefault(k, []).append(time.perf_counter() - t0)
        go.wait()


for enc in (False, True):
    n = 300
    # alone: one thread
    out = {}
    b = threading.Barrier(2)
    g = threading.Barrier(2)
    t = threading.Thread(target=worker, args=(0, n, enc, out, b, g))
    t.start()
    b.wait()
    g.wait()
    g.wait()
    g.wait()
    t.join()
    alone = out[0][1]
    out = {}
    b = threading.Barrier(3)
    g = threading.Barrier(3)
    ts = [threading.Thread(target=worker, args=(k, n, enc, out, b, g)) for k in range(2)]
    [t.start() for t in ts]
    b.wait()
    t0 = time.perf_counter()
    g.wait()
    g.wait()
    t1 = time.perf_counter()
    g.wait()
    [t.join() for t in ts]
    par = t1 - t0
    print(
        "env+encode" if enc else "env only",
        f"one thread {n} steps {alone:.2f} s; two threads {2 * n} steps {par:.2f} s; speed-up {2 * alone / par:.2f}",
    )
