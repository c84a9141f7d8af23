"""Lower a process's CPU priority so that it takes only what the others leave: every thread's niceness and,
where the kernel groups processes by session (`kernel.sched_autogroup_enabled`), its session group's.

    from common.runtime.priority import lower_priority
    got = lower_priority(pid, 10)   # {"threads": [10], "autogroup": 10}

On Linux a nice value belongs to a thread (threads made later inherit it from the one that makes them), and
with autogroups the scheduler first shares the CPU between session groups, weighted by the group's nice value,
and only then between the threads of a group by theirs. A service the supervisor starts leads a session of its
own, so its threads' niceness alone does not make it yield to the other services: the group's must drop too.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

log = logging.getLogger("common.runtime.priority")


def autogroup_nice(pid: int) -> int | None:
    """The nice value of `pid`'s session group (None where the kernel has no autogroups)."""
    try:
        text = Path(f"/proc/{pid}/autogroup").read_text()  # "/autogroup-123 nice 0"
    except OSError:
        return None
    try:
        return int(text.rsplit("nice", 1)[1])
    except (IndexError, ValueError):
        return None


def check_nice(name: str, nice: int) -> None:
    """Raise ValueError unless `nice` is a niceness this module sets (0-19)."""
    if not 0 <= nice <= 19:
        raise ValueError(f"{name}: expected 0-19, got {nice}")


def lower_priority(pid: int, nice: int) -> dict:
    """Lower every thread of `pid` to niceness `nice` (one already nicer keeps its own) and set its session
    group to `nice` (0-19; raising a priority needs privileges, lowering one does not); returns what each reads
    back: {"threads": sorted distinct values, "autogroup": the group's or None}. A thread that ends meanwhile is
    skipped; a group that refuses is logged."""
    check_nice("nice", nice)
    threads = set()
    for tid in sorted(int(t) for t in os.listdir(f"/proc/{pid}/task")):
        try:  # never raised: a thread that asked for less (Mesa's background queues run at 19) keeps it
            os.setpriority(os.PRIO_PROCESS, tid, max(nice, os.getpriority(os.PRIO_PROCESS, tid)))
            threads.add(os.getpriority(os.PRIO_PROCESS, tid))
        except ProcessLookupError:
            continue
    group = Path(f"/proc/{pid}/autogroup")
    if group.exists():
        try:
            group.write_text(str(nice))
        except OSError as exc:
            log.warning("could not lower the session group's priority of process %d (%s)", pid, exc)
    return {"threads": sorted(threads), "autogroup": autogroup_nice(pid)}


def lower_own_priority(nice: int, who: str) -> None:
    """A service lowering itself as it starts (before the bus, whose threads then inherit it): every thread and
    its session group to `nice`; nothing at 0; a refusal is logged, never fatal."""
    if not nice:
        return
    try:
        lower_priority(os.getpid(), nice)
    except OSError as exc:
        log.warning("%s: could not lower its priority (%s)", who, exc)
