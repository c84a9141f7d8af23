"""Files that survive crashes and full disks: durable atomic writes, two generations, corrupt files aside.

A write goes to a temporary file in the same folder, is fsync'ed, the current file becomes the
previous generation (``<name>.prev``), the temporary file takes the name, and the folder is fsync'ed:
a kill -9 or a power cut at any moment leaves the current or the previous generation whole.

A file that fails to load (truncated, corrupt) is moved aside as ``<name>.corrupt-<time>``, logged,
and the previous generation is used; with none left, :class:`CorruptFileError` says so plainly.

Disk errors (ENOSPC, EIO, ...) while writing never escape :meth:`Persister.write`: they are logged,
counted (``persist_errors``) and the caller tries again later.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")
PREV_SUFFIX = ".prev"


class CorruptFileError(RuntimeError):
    """Neither the file nor its previous generation could be loaded."""


class ConfigMismatchError(RuntimeError):
    """A whole, loadable file written under other settings (obs_dim, capacity, hidden sizes) than the run's
    config. It is not corrupt: never set aside, never silently replaced. The service refuses to start and
    exits with :data:`EXIT_CONFIG`; the operator restores the config, or starts without --resume."""


EXIT_CONFIG = 78  # sysexits.h EX_CONFIG: a restart cannot help (the same file meets the same config)


def previous(path: Path) -> Path:
    return path.with_name(path.name + PREV_SUFFIX)


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None], keep_previous: bool = True, fsync: bool = True) -> None:
    """Write through a temporary file, fsync it, keep the old file as ``.prev``, rename, fsync the folder.

    Readers never see half a file. Raises OSError on disk errors (after removing the temporary file).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        if keep_previous and path.exists():
            os.replace(path, previous(path))
        os.replace(tmp, path)
        if fsync:
            fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def clean_temp(path: Path) -> int:
    """Remove temporary files a killed writer of ``path`` left behind; returns how many."""
    path = Path(path)
    n = 0
    if path.parent.is_dir():
        for tmp in path.parent.glob(f".{path.name}.*.tmp"):
            try:
                tmp.unlink()
                n += 1
            except OSError as exc:
                log.warning("could not remove stale temporary file %s: %s", tmp, exc)
    if n:
        log.info("removed %d stale temporary file(s) of %s", n, path)
    return n


def set_aside(path: Path, reason: object) -> Path:
    """Move a file that failed to load out of the way (``<name>.corrupt-<time>``) and log why."""
    aside = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
    os.replace(path, aside)
    log.error("%s could not be loaded (%s); moved aside to %s", path, reason, aside.name)
    return aside


def load_generations(path: Path, load: Callable[[Path], T], what: str = "file") -> tuple[T, Path] | None:
    """Load ``path``, else its previous generation; ``None`` when neither exists.

    A generation that raises on load is set aside; if every existing generation fails,
    :class:`CorruptFileError` is raised naming the files set aside.
    """
    path = Path(path)
    clean_temp(path)
    aside = []
    for candidate in (path, previous(path)):
        if not candidate.exists():
            continue
        try:
            value = load(candidate)
        except ConfigMismatchError:  # a good file for another config: refuse, keep it where it is
            raise
        except Exception as exc:  # any parse error: torch, numpy, zipfile, json, ...
            aside.append(set_aside(candidate, exc))
            continue
        if candidate != path:
            log.warning("using the previous generation of the %s: %s", what, candidate)
        return value, candidate
    if aside:
        raise CorruptFileError(
            f"the {what} {path} and its previous generation could not be loaded; moved aside: "
            f"{', '.join(p.name for p in aside)}. Start without --resume to begin afresh."
        )
    return None


class Persister:
    """Durable writes for a service: disk errors are logged, counted and retried, never raised."""

    def __init__(self, retry_s: float = 5.0):
        self.errors = 0
        self.retry_s = retry_s
        self.last_error = ""

    def write(self, path: Path, write: Callable[[Path], None], what: str = "file") -> bool:
        try:
            atomic_write(path, write)
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.error("writing the %s %s failed (%s); persist_errors=%d, retrying in %.0f s", what, path, exc,
                      self.errors, self.retry_s)
            return False
        return True
