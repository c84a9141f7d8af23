"""The replay's append-only log: accepted transition messages, group-committed, replayed on restart.

Segments ``log-<n>.bin`` hold frames ``b"MACL" + <u32 length> + payload`` (the payload is the
transitions message as it arrived; its arrays carry their own CRC-32). An append is one ``writev``
(the kernel copies the payload once, without the GIL); :meth:`ReplayLog.sync` fsyncs about once a
second (a group commit). A snapshot rotates
to a new segment and records it: recovery loads the snapshot, then reads the segments from there on.
A torn last frame (a kill in the middle of a write) ends its segment's replay.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import threading
from collections.abc import Iterator
from pathlib import Path

from common.persist import fsync_dir

log = logging.getLogger(__name__)

MAGIC = b"MACL"
_HEADER = struct.Struct("<4sI")
_SEGMENT_RE = re.compile(r"log-(\d{8})\.bin")
MAX_FRAME = 256 << 20


def segment_path(folder: Path, n: int) -> Path:
    return Path(folder) / f"log-{n:08d}.bin"


def segments(folder: Path) -> list[int]:
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(int(m.group(1)) for p in folder.iterdir() if (m := _SEGMENT_RE.fullmatch(p.name)))


def read_segments(folder: Path, first: int) -> Iterator[bytes]:
    """Payloads of every frame in segments ``first`` onwards, in order; stops a segment at a torn frame."""
    for n in segments(folder):
        if n < first:
            continue
        path = segment_path(folder, n)
        with open(path, "rb") as fh:
            data = fh.read()
        pos = 0
        while pos < len(data):
            if pos + _HEADER.size > len(data):
                log.warning("%s: torn frame header at byte %d of %d; the rest is ignored", path.name, pos, len(data))
                break
            magic, length = _HEADER.unpack_from(data, pos)
            end = pos + _HEADER.size + length
            if magic != MAGIC or length > MAX_FRAME or end > len(data):
                log.warning("%s: bad or torn frame at byte %d of %d; the rest is ignored", path.name, pos, len(data))
                break
            yield data[pos + _HEADER.size : end]
            pos = end


def _open_segment(path: Path) -> int:
    """Open (create) a segment and fsync its folder: after a power cut the new name is still there, so the
    frames group-committed into it (and called durable) are found by recovery."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fsync_dir(path.parent)
    except OSError:
        os.close(fd)
        raise
    return fd


class ReplayLog:
    """Appends (any thread, under the caller's lock) and group commits (one thread)."""

    def __init__(self, folder: Path, fresh: bool):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if fresh:
            for n in segments(self.folder):
                segment_path(self.folder, n).unlink()
        existing = segments(self.folder)
        self.segment = (existing[-1] + 1) if existing else 1
        self._fh: int | None = _open_segment(segment_path(self.folder, self.segment))
        self._io_lock = threading.Lock()  # orders flush/rotate against appends from Zenoh threads
        self.bytes_written = 0
        self.commits = 0

    def append(self, payload: bytes | memoryview) -> None:
        with self._io_lock:
            if self._fh is None:
                raise OSError(f"replay log segment {self.segment} could not be opened")
            header = _HEADER.pack(MAGIC, len(payload))
            n = os.writev(self._fh, [header, payload])
            if n != len(header) + len(payload):  # a short write (a full disk): the frame is torn
                raise OSError(f"short write to the replay log ({n} of {len(header) + len(payload)} bytes)")
            self.bytes_written += n

    def flush(self) -> int:
        """The fd to fsync for everything appended so far (appends are already in the OS's hands)."""
        with self._io_lock:
            if self._fh is None:
                raise OSError(f"replay log segment {self.segment} could not be opened")
            return self._fh

    def sync(self, fd: int) -> None:
        """fsync what :meth:`flush` handed over (outside the replay's lock: appends go on meanwhile)."""
        os.fsync(fd)
        self.commits += 1

    def rotate(self) -> int:
        """Close the current segment (flushed and fsync'ed) and start the next; returns its number.

        The next segment is started even when closing this one failed (a full disk): the caller's
        snapshot holds everything up to here. Raises the first OSError after switching."""
        with self._io_lock:
            error = None
            if self._fh is not None:
                try:
                    os.fsync(self._fh)
                except OSError as exc:
                    error = exc
                os.close(self._fh)
            self.segment += 1
            try:
                self._fh = _open_segment(segment_path(self.folder, self.segment))
            except OSError as exc:
                self._fh = None
                error = error or exc
            if error is not None:
                raise error
            return self.segment

    def drop_before(self, n: int) -> int:
        """Delete segments older than ``n`` (their frames are in a durable snapshot)."""
        gone = 0
        for s in segments(self.folder):
            if s < n:
                segment_path(self.folder, s).unlink(missing_ok=True)
                gone += 1
        return gone

    def close(self) -> None:
        with self._io_lock:
            if self._fh is not None:
                try:
                    os.fsync(self._fh)
                finally:
                    os.close(self._fh)
                    self._fh = None
