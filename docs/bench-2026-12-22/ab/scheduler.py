"""The 2x4 layout in turns under scheduler settings applied from outside to every thread of the services: actors at
SCHED_BATCH, everything at SCHED_BATCH, each actor pinned to a core, a 20 ms EEVDF slice for the actors, the learner
pinned to a core of its own.

    .venv/bin/python docs/bench-2026-12-22/ab/scheduler.py \
        base,batch_actors,batch_all,pin_split,slice20,pin_learner 3 OUT.jsonl
"""

import ctypes
import json
import os
import sys
import time

from cpu_split import measure, system_2x4

from benchmarks.figures import number
from common.config import load_config

libc = ctypes.CDLL(None, use_errno=True)


class Attr(ctypes.Structure):
    _fields_ = [
        ("size", ctypes.c_uint32),
        ("policy", ctypes.c_uint32),
        ("flags", ctypes.c_uint64),
        ("nice", ctypes.c_int32),
        ("prio", ctypes.c_uint32),
        ("runtime", ctypes.c_uint64),
        ("deadline", ctypes.c_uint64),
        ("period", ctypes.c_uint64),
        ("umin", ctypes.c_uint32),
        ("umax", ctypes.c_uint32),
    ]


def tids(pid):
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def set_slice(pid, ns):
    for t in tids(pid):
        nice = os.getpriority(os.PRIO_PROCESS, t)
        a = Attr(56, 0, 0, nice, 0, ns, 0, 0, 0, 0)
        if libc.syscall(314, t, ctypes.byref(a), 0) != 0:
            raise OSError(ctypes.get_errno(), "sched_setattr")


def batch(pid):
    for t in tids(pid):
        os.sched_setscheduler(t, os.SCHED_BATCH, os.sched_param(0))


def pin(pid, cpus):
    for t in tids(pid):
        os.sched_setaffinity(t, cpus)


def variant(name, pids):
    a0, a1, l = pids["actor/0"], pids["actor/1"], pids["learner/0"]
    if name == "base":
        return
    if name == "batch_actors":
        batch(a0)
        batch(a1)
    elif name == "batch_all":
        batch(a0)
        batch(a1)
        batch(l)
    elif name == "pin_split":
        pin(a0, {0})
        pin(a1, {1})
    elif name == "slice20":
        set_slice(a0, 20_000_000)
        set_slice(a1, 20_000_000)
    elif name == "pin_learner":
        pin(l, {1})
        pin(a0, {0})
        pin(a1, {0, 1})
    else:
        raise ValueError(name)


def one(cfg, name, window):
    with system_2x4(cfg, name) as run:
        run.wait(lambda: number(run.stats("learner"), "updates") > 20, 240)
        variant(name, {f"{c.service}/{c.id}": c.proc.pid for c in run.sup.children})
        time.sleep(3)
        return {"variant": name, **measure(run, 2, window)}


def main():
    cfg = load_config(None)
    variants = sys.argv[1].split(",")
    rounds = int(sys.argv[2])
    out = sys.argv[3]
    for r in range(rounds):
        for v in variants:
            rec = one(cfg, v, 15.0)
            rec["round"] = r
            print(json.dumps(rec), flush=True)
            with open(out, "a") as f:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
