"""Layouts of the whole system in turns, as the bench's system runs take them (narrow limiter window): env steps/s,
updates/s and each process's CPU over 15 s windows.

    .venv/bin/python docs/bench-2026-12-22/ab/layouts.py 2x4,2x8,3x4,1x8 3 OUT.jsonl
"""

import json
import sys
import time

from cpu_split import measure, system_layout

from benchmarks.figures import number
from common.config import load_config


def one(cfg, n, envs, window=15.0):
    with system_layout(cfg, f"lay{n}x{envs}", n, envs) as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        time.sleep(3)
        return {"layout": f"{n}x{envs}", **measure(run, n, window)}


def main():
    cfg = load_config(None)
    layouts = [tuple(map(int, s.split("x"))) for s in sys.argv[1].split(",")]
    for r in range(int(sys.argv[2])):
        for n, e in layouts:
            rec = one(cfg, n, e)
            rec["round"] = r
            print(json.dumps(rec), flush=True)
            with open(sys.argv[3], "a") as f:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
