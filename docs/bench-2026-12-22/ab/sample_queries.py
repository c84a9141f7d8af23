"""The 2x4 layout in turns with the learner's sample queries as configured (4 batches a query, 4 in flight) and fewer,
larger ones (16 batches a query, 2 in flight): does the learner blocking and waking less often help the actors?

    .venv/bin/python docs/bench-2026-12-22/ab/sample_queries.py >> sample_queries.jsonl
"""

import json
import time

from cpu_split import measure, system_layout

from benchmarks.figures import number
from common.config import load_config


def one(cfg, batches_per_query: int, prefetch: int) -> dict:
    learner = {"batches_per_query": batches_per_query, "prefetch": prefetch}
    with system_layout(cfg, f"queries{batches_per_query}", learner=learner) as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        time.sleep(3)
        return {"batches_per_query": batches_per_query, "prefetch": prefetch, **measure(run, 2, 15.0)}


if __name__ == "__main__":
    cfg = load_config(None)
    for r in range(3):
        for bpq, prefetch in ((4, 4), (16, 2)):
            print(json.dumps({"round": r, **one(cfg, bpq, prefetch)}), flush=True)
