"""Does the limit of two cores hold? The bench's bare env + encode loop and bare learner loop, one process alone,
then two at once (one a core), in turns.

    .venv/bin/python docs/bench-2026-12-20/ab/bare_pairs.py ROUNDS > bare-pairs.jsonl
"""

import json
import multiprocessing as mp
import sys

from benchmarks.figures import bare_env_and_encode, bare_learner_updates_per_s
from common.config import load_config


def work(kind: str, steps: int, q) -> None:
    cfg = load_config(None)
    if kind == "env":
        q.put(bare_env_and_encode(cfg, steps))
    else:
        q.put({"updates_per_s": bare_learner_updates_per_s(cfg, steps)})


def run(kind: str, n: int, steps: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=work, args=(kind, steps, q)) for _ in range(n)]
    for p in procs:
        p.start()
    out = [q.get() for _ in procs]
    for p in procs:
        p.join()
    return out


def main() -> None:
    for r in range(int(sys.argv[1])):
        for kind in ("env", "learner"):
            for n in (1, 2):
                print(json.dumps({"round": r, "kind": kind, "procs": n, "results": run(kind, n, 1500)}), flush=True)


if __name__ == "__main__":
    main()
