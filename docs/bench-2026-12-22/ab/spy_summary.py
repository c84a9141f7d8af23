"""The share of actor/0's main-thread samples (py-spy, wall clock, 200 Hz, 20 s) under each function.

    .venv/bin/python docs/bench-2026-12-22/ab/spy_summary.py docs/bench-2026-12-22/ab/actor-py-spy.txt.gz
"""

import collections
import gzip
import sys

KEYS = ["step (common/agent/actor.py", "step (common/sim/env.py", "policy_obs", "render",
        "compute (common/sim/controller.py", "reset", "actions (common/agent/actor.py", "load (common/agent/actor.py",
        "rows_to_batch", "add_rows", "flush (services/actor/server.py", "sync_with_replay", "maybe_publish_stats"]


def main(path: str) -> None:
    under: collections.Counter = collections.Counter()
    total = 0
    with gzip.open(path, "rt") as f:
        for line in f:
            stack, n = line.rsplit(" ", 1)
            if "MainThread" not in stack.split(";")[0]:
                continue
            total += int(n)
            for k in KEYS:
                if k in stack:
                    under[k] += int(n)
    for k in KEYS:
        print(f"{under[k] / total:6.3f}  {k}")


if __name__ == "__main__":
    main(sys.argv[1])
