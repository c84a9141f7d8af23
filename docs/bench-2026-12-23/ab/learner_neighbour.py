"""The bench's two bare costs measured on core 0 with core 1 idle or busy, in turns: the bare learner's update
(`bare_learner_updates_per_s`) and the bare env step + encode (`bare_env_and_encode`, images in batches of 64), each
alone, beside an env loop (env step + encode in batches of 8) pinned to core 1, and beside a bare learner there.
The bench's system limit takes both costs from runs with the other core idle.

    .venv/bin/python docs/bench-2026-12-23/ab/learner_neighbour.py ROUNDS OUT.jsonl
"""

import json
import multiprocessing as mp
import os
import sys
import time

from benchmarks.figures import bare_env_and_encode, bare_learner_updates_per_s
from common.config import load_config


def env_loop(stop):
    os.sched_setaffinity(0, {1})
    cfg = load_config(None)
    while not stop.is_set():
        bare_env_and_encode(cfg, 200, batch=8)


def learner_loop(stop):
    os.sched_setaffinity(0, {1})
    cfg = load_config(None)
    while not stop.is_set():
        bare_learner_updates_per_s(cfg, 200)


def measured(cfg, what: str) -> dict:
    if what == "learner":
        return {"update_ms": 1e3 / bare_learner_updates_per_s(cfg, 1000)}
    p = bare_env_and_encode(cfg, 1000)
    return {"env_step_ms": p["env_step_ms"], "encode_ms_per_image": p["encode_ms_per_image"]}


def main():
    os.sched_setaffinity(0, {0})
    cfg = load_config(None)
    measured(cfg, "learner")
    measured(cfg, "env")
    ctx = mp.get_context("spawn")
    for r in range(int(sys.argv[1])):
        for what in ("learner", "env"):
            for name, fn in (("idle", None), ("env loop", env_loop), ("learner", learner_loop)):
                stop = ctx.Event()
                p = None
                if fn is not None:
                    p = ctx.Process(target=fn, args=(stop,))
                    p.start()
                    time.sleep(6)  # imports, the env and the first loop
                rec = {"round": r, "measured": what, "core_1": name, **measured(cfg, what)}
                print(json.dumps(rec), flush=True)
                with open(sys.argv[2], "a") as f:
                    f.write(json.dumps(rec) + "\n")
                if p is not None:
                    stop.set()
                    p.join()


if __name__ == "__main__":
    main()
