"""The bench's bare env + encode loop and bare learner loop alone, then side by side (one a core), in turns."""

import json
import multiprocessing as mp
import sys

from benchmarks.figures import bare_env_and_encode, bare_learner_updates_per_s
from common.config import load_config


def work(kind, steps, q):
    cfg = load_config(None)
    q.put(
        (
            kind,
            bare_env_and_encode(cfg, steps)
            if kind == "env"
            else {"updates_per_s": bare_learner_updates_per_s(cfg, steps)},
        )
    )


def run(kinds, steps=1500):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=work, args=(k, steps, q)) for k in kinds]
    for p in ps:
        p.start()
    out = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return out


if __name__ == "__main__":
    for r in range(int(sys.argv[1])):
        for kinds in (["env"], ["learner"], ["env", "learner"]):
            print(json.dumps({"round": r, "procs": kinds, "results": run(kinds)}), flush=True)
