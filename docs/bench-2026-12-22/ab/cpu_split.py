"""Where the two cores go in the bench's 2x4 system layout: each process's CPU over a window (from /proc), beside
the bare costs measured just before."""

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.figures import ServiceRun, bare_env_and_encode, bare_learner_updates_per_s, number
from common.config import load_config


def cpu(pid):
    with open(f"/proc/{pid}/stat") as f:
        t = f.read().rsplit(")", 1)[1].split()
    return (int(t[11]) + int(t[12])) / os.sysconf("SC_CLK_TCK")


def system_layout(cfg, name: str, actors: int = 2, envs: int = 4, learner: dict | None = None) -> ServiceRun:
    """A bench system layout at its narrow limiter window (as `benchmarks.figures.system_figures` runs it);
    `learner`: more `[learner]` settings."""
    tmp = Path(tempfile.mkdtemp(prefix=f"mac-{name}-"))
    layout = [("replay", "0"), ("learner", "0")] + [("actor", str(i)) for i in range(actors)]
    ag = cfg.agent
    narrow = max(ag.samples_per_insert * cfg.actor.publish_batch * 2, 4 * ag.batch_size)
    return ServiceRun(
        cfg,
        layout,
        tmp,
        name,
        actor={"envs_per_actor": envs},
        replay={"snapshot_interval_s": 0.0},
        agent={"error_buffer": narrow, "min_size_to_sample": 500},
        learner={"checkpoint_interval_s": 0.0, **(learner or {})},
    )


def system_2x4(cfg, name: str) -> ServiceRun:
    return system_layout(cfg, name)


def measure(run: ServiceRun, actors: int, seconds: float) -> dict:
    """Env steps/s, updates/s and each service's share of a core over `seconds` of a started layout."""
    pids = {f"{c.service}/{c.id}": c.proc.pid for c in run.sup.children}

    def snap():
        return (
            sum(number(run.stats("actor", str(i)), "env_steps") for i in range(actors)),
            number(run.stats("learner"), "updates"),
            {k: cpu(p) for k, p in pids.items()},
            time.monotonic(),
        )

    a = snap()
    time.sleep(seconds)
    b = snap()
    dt = b[3] - a[3]
    steps, updates = (b[0] - a[0]) / dt, (b[1] - a[1]) / dt
    share = {k: round((b[2][k] - a[2][k]) / dt, 3) for k in pids}
    return {
        "env_steps_per_s": steps,
        "updates_per_s": updates,
        "cpu": share,
        "actor_cpu_ms_per_step": 1e3 * sum(v for k, v in share.items() if k.startswith("actor")) / steps,
        "learner_cpu_ms_per_update": 1e3 * share["learner/0"] / updates,
    }


def main() -> None:
    cfg = load_config(sys.argv[1] if len(sys.argv) > 1 else None)
    parts = bare_env_and_encode(cfg, 1000)
    upd = bare_learner_updates_per_s(cfg, 1000)
    with system_2x4(cfg, "cpu-split") as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        time.sleep(3)
        pids = {f"{c.service}/{c.id}": c.proc.pid for c in run.sup.children}
        pids["bench (router, supervisor)"] = os.getpid()

        def counters():
            return (
                {k: cpu(p) for k, p in pids.items()},
                sum(number(run.stats("actor", str(i)), "env_steps") for i in (0, 1)),
                number(run.stats("learner"), "updates"),
                time.monotonic(),
            )

        a = counters()
        time.sleep(20)
        b = counters()
        dt = b[3] - a[3]
        share = {k: (b[0][k] - a[0][k]) / dt for k in pids}
        steps = (b[1] - a[1]) / dt
        updates = (b[2] - a[2]) / dt
        actors_cpu = share["actor/0"] + share["actor/1"]
        out = {
            "config": sys.argv[1] if len(sys.argv) > 1 else None,
            "bare": parts,
            "bare_updates_per_s": upd,
            "cpu_share": share,
            "env_steps_per_s": steps,
            "updates_per_s": updates,
            "actor_cpu_ms_per_env_step": 1e3 * actors_cpu / steps,
            "bare_env_plus_encode_ms": parts["env_step_ms"] + parts["encode_ms_per_image"],
            "learner_cpu_ms_per_update": 1e3 * share["learner/0"] / updates,
            "bare_update_ms": 1e3 / upd,
            "total_cpu": sum(share.values()),
        }
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
