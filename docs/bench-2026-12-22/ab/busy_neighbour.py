"""CPU per bare env step + 4 encoded images (one env loop's process time), in turns: alone; beside a spinning process or
one that streams 16 MB through the caches, on the other core; and two, three or four loops at once on the two cores.

    .venv/bin/python docs/bench-2026-12-22/ab/busy_neighbour.py 3 alone,spinner,mem_spinner,pair  # busy_neighbour.jsonl
    .venv/bin/python docs/bench-2026-12-22/ab/busy_neighbour.py 2 alone,pair,trio,quad  # timeslice.jsonl
"""

import json
import multiprocessing as mp
import sys

import numpy as np
from trio import env_loop  # beside this script: puts ("env", CPU ms a step, wall ms a step)


def spin(stop):
    x = 0
    while not stop.is_set():
        for _ in range(10000):
            x += 1


def mem_spin(stop):
    a = np.zeros(16 << 20, np.uint8)  # 16 MB: streams through L3
    while not stop.is_set():
        a += 1


def run(kind, steps=500):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    stop = ctx.Event()
    side = []
    if kind == "spinner":
        side = [ctx.Process(target=spin, args=(stop,))]
    elif kind == "mem_spinner":
        side = [ctx.Process(target=mem_spin, args=(stop,))]
    n_env = {"pair": 2, "trio": 3, "quad": 4}.get(kind, 1)
    envs = [ctx.Process(target=env_loop, args=(steps, q)) for _ in range(n_env)]
    for p in side + envs:
        p.start()
    out = [q.get()[1] for _ in envs]
    stop.set()
    for p in side + envs:
        p.join()
    return out


if __name__ == "__main__":
    for r in range(int(sys.argv[1])):
        for kind in sys.argv[2].split(","):
            print(
                json.dumps({"round": r, "kind": kind, "cpu_ms_per_step": [round(x, 3) for x in run(kind)]}), flush=True
            )
