"""The 2x4 layout in turns with the learner's sample queries as configured (4 batches a query, 4 in flight) and fewer,
larger ones (16 batches a query, 2 in flight): does the learner blocking and waking less often help the actors?

    .venv/bin/python docs/bench-2026-12-22/ab/sample_queries.py >> sample_queries.jsonl
"""

import json
import tempfile
import time
from pathlib import Path

from cpu_split import measure

from benchmarks.figures import ServiceRun, number
from common.config import load_config


def one(cfg, batches_per_query: int, prefetch: int) -> dict:
    ag = cfg.agent
    narrow = max(ag.samples_per_insert * cfg.actor.publish_batch * 2, 4 * ag.batch_size)
    layout = [("replay", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")]
    learner = {"checkpoint_interval_s": 0.0, "batches_per_query": batches_per_query, "prefetch": prefetch}
    with ServiceRun(
        cfg,
        layout,
        Path(tempfile.mkdtemp(prefix="mac-queries-")),
        f"queries{batches_per_query}",
        actor={"envs_per_actor": 4},
        replay={"snapshot_interval_s": 0.0},
        agent={"error_buffer": narrow, "min_size_to_sample": 500},
        learner=learner,
    ) as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        time.sleep(3)
        m = measure(run, 2, 15.0)
    actors = sum(v for k, v in m["cpu"].items() if k.startswith("actor"))
    return {
        "batches_per_query": batches_per_query,
        "prefetch": prefetch,
        **m,
        "actor_cpu_ms_per_step": 1e3 * actors / m["env_steps_per_s"],
        "learner_cpu_ms_per_update": 1e3 * m["cpu"]["learner/0"] / m["updates_per_s"],
    }


if __name__ == "__main__":
    cfg = load_config(None)
    for r in range(3):
        for bpq, prefetch in ((4, 4), (16, 2)):
            print(json.dumps({"round": r, **one(cfg, bpq, prefetch)}), flush=True)
