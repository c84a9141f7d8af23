"""A signal handler must never set an Event itself: it may run inside that Event's wait(), holding its lock."""

import subprocess
import sys

PROBE = """
import signal, threading, sys
from common.service import signal_setter
stop = threading.Event()
handler = signal_setter(stop, lambda signum: None) if sys.argv[1] == "setter" else (lambda s, f: stop.set())
with stop._cond:           # where a handler can find the main thread: inside stop.wait(), the lock held
    handler(signal.SIGTERM, None)
print("set" if stop.wait(5.0) else "not set")
"""


def _probe(which: str, timeout: float = 20.0) -> subprocess.CompletedProcess | None:
    try:
        return subprocess.run([sys.executable, "-c", PROBE, which], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None


def test_the_signal_setter_sets_the_event_once_its_lock_is_free():
    out = _probe("setter")
    assert out is not None and out.returncode == 0 and out.stdout.strip() == "set", out


def test_setting_the_event_inside_the_handler_deadlocks_which_is_why():
    assert _probe("plain", timeout=6.0) is None  # the plain handler blocks on the lock its own thread holds, for good
