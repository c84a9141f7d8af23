"""`common.runtime.priority`: a real child process, leading a session of its own as the supervisor starts every
service, with threads made before and after its priority is lowered."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.runtime.priority import autogroup_nice, lower_priority

CHILD = """
import sys, threading, time
stop = threading.Event()
for _ in range(3):
    threading.Thread(target=stop.wait, daemon=True).start()
print("ready", flush=True)
sys.stdin.readline()          # the test lowered the priority: make one thread more, then report every one
threading.Thread(target=stop.wait, daemon=True).start()
time.sleep(0.2)
print("made", flush=True)
sys.stdin.readline()
"""


def _nice_of_threads(pid: int) -> list[int]:
    return sorted({os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir(f"/proc/{pid}/task")})


def test_every_thread_and_the_session_group_are_lowered_and_later_threads_inherit():
    mine = autogroup_nice(os.getpid())
    p = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        assert len(os.listdir(f"/proc/{p.pid}/task")) >= 4 and _nice_of_threads(p.pid) == [0]
        got = lower_priority(p.pid, 7)
        assert got["threads"] == [7] and _nice_of_threads(p.pid) == [7]
        if Path(f"/proc/{p.pid}/autogroup").exists():  # kernels with session groups: the group's value too
            assert got["autogroup"] == autogroup_nice(p.pid) == 7
        else:
            assert got["autogroup"] is None
        assert autogroup_nice(os.getpid()) == mine  # the caller's own group is left as it was
        assert lower_priority(p.pid, 3)["threads"] == [7]  # never raised: a thread already nicer keeps its own
        p.stdin.write("\n")
        p.stdin.flush()
        assert p.stdout.readline().strip() == "made"
        assert len(os.listdir(f"/proc/{p.pid}/task")) >= 5 and _nice_of_threads(p.pid) == [7]
    finally:
        p.kill()
        p.wait(10)


def test_out_of_range_is_refused_and_a_gone_process_is_an_error():
    with pytest.raises(ValueError, match="0-19"):
        lower_priority(os.getpid(), 20)
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait(10)
    time.sleep(0.05)
    with pytest.raises(FileNotFoundError):
        lower_priority(p.pid, 5)


def test_actor_nice_is_range_checked():
    from common.config import ConfigError, load_config

    assert load_config(None).actor.nice == 5  # the actors yield to the learner by default
    assert load_config(None, {"actor.nice": 0}).actor.nice == 0  # 0 leaves priorities alone
    with pytest.raises(ConfigError, match="actor.nice"):
        load_config(None, {"actor.nice": 20})
