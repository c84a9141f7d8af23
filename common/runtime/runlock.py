"""One run, one set of processes: an exclusive lock on the run folder, shared by every process of the run.

`mac up` takes ``<run>/run.lock`` (flock, exclusive) before it writes anything, and hands the locked
file to the supervisor and, through it, to every service (an inherited descriptor shares the lock).
The lock is free again only when the last process of the run has exited, whoever killed whom:
a second `mac up` on the run is refused while any of them lives, and the processes of a run are
exactly those that hold ``run.lock`` open (`holders`), never a pid that merely appears in a file.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_NAME = "run.lock"
FD_ENV = "MAC_RUN_LOCK_FD"


class RunBusy(RuntimeError):
    def __init__(self, path: Path, pids: list[int]):
        self.pids = pids
        who = ", ".join(map(str, pids)) if pids else "unknown (not visible from here)"
        super().__init__(f"run folder {path.parent} is in use by process(es) {who}; stop them with mac down")


def lock_path(run_root: Path) -> Path:
    return Path(run_root) / LOCK_NAME


def holders(run_root: Path) -> list[int]:
    """Pids of the processes that hold the run's lock file open (the run's processes)."""
    return file_holders(lock_path(run_root))


def file_holders(path: Path) -> list[int]:
    """Pids of the processes that hold the file `path` open."""
    target = os.path.realpath(path)
    pids = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            fds = os.scandir(f"/proc/{entry.name}/fd")
        except OSError:
            continue
        with fds:
            for fd in fds:
                try:
                    if os.readlink(fd.path) == target:
                        pids.append(int(entry.name))
                        break
                except OSError:
                    continue
    return sorted(pids)


def try_lock(run_root: Path) -> int | None:
    """The locked descriptor, or None when another process of the run holds it."""
    return try_lock_file(lock_path(run_root))


def try_lock_file(path: Path) -> int | None:
    """An exclusive flock on `path` (created, folders too), or None when another process holds it. The lock
    lasts as long as the descriptor (not inherited by exec'ed children: O_CLOEXEC); the kernel frees it at exit."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def acquire(run_root: Path) -> int:
    """Lock the run folder for this process; raises RunBusy naming the pids that hold it."""
    fd = try_lock(run_root)
    if fd is None:
        raise RunBusy(lock_path(run_root), [p for p in holders(run_root) if p != os.getpid()])
    return fd


def is_free(run_root: Path) -> bool:
    fd = try_lock(run_root)
    if fd is None:
        return False
    os.close(fd)
    return True


def inherited_fd() -> int | None:
    """The lock descriptor a parent (`mac up --detach`) handed over, if any."""
    raw = os.environ.get(FD_ENV)
    if not raw:
        return None
    try:
        fd = int(raw)
        os.fstat(fd)
    except (ValueError, OSError):
        return None
    return fd


def pid_alive(pid) -> bool:
    """Whether process `pid` runs (a zombie, exited but not yet reaped, counts as gone)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True
