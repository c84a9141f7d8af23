"""The replay's append-only log: accepted transition messages, group-committed, replayed on restart.

Segments ``log-<n>.bin`` hold frames ``b"MACL" + <u32 length> + payload`` (the payload is the
transitions message as it arrived; its arrays carry their own CRC-32). An append only queues the
frame in memory; a writer thread of the log writes the queued frames with one ``writev`` (the kernel
copies them once, without the GIL) each time they pass ``buffer_bytes``, and at each group commit
(:meth:`ReplayLog.flush` then :meth:`ReplayLog.sync`, about once a second), which returns only once
every frame appended before the flush is written and fsync'ed. So ingest never waits on the disk
(unless the writer falls ``max_queued_bytes`` behind), and what the replay calls durable is on disk:
a kill -9 loses only frames no commit has reported. A snapshot rotates to a new segment and records
it: recovery loads the snapshot, then reads the segments from there on. A torn last frame (a kill in
the middle of a write) ends its segment's replay.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import threading
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from common.persist import fsync_dir

log = logging.getLogger(__name__)

MAGIC = b"MACL"
_HEADER = struct.Struct("<4sI")
_SEGMENT_RE = re.compile(r"log-(\d{8})\.bin")
MAX_FRAME = 256 << 20
BUFFER_BYTES = 2 << 20  # queued frames are written once they pass this (and at every commit)
_IOV_MAX = os.sysconf("SC_IOV_MAX") if hasattr(os, "sysconf") else 1024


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


def _write_all(fd: int, chunks: list[bytes | memoryview], size: int) -> None:
    """Write `chunks` (``size`` bytes in all, none empty) at the end of `fd`, ``IOV_MAX`` buffers a ``writev``,
    going on after a partial write; a full disk raises (ENOSPC) and leaves the last frame torn."""
    pos = done = 0
    while pos < len(chunks):
        n = os.writev(fd, chunks[pos : pos + _IOV_MAX])
        if n <= 0:
            raise OSError(f"replay log: writev wrote nothing ({done} of {size} bytes written)")
        done += n
        while pos < len(chunks) and n >= len(chunks[pos]):
            n -= len(chunks[pos])
            pos += 1
        if n:  # the tail of a buffer written in part
            chunks[pos] = memoryview(chunks[pos])[n:]


class ReplayLog:
    """Appends and commits from any thread (the replay calls them under its lock); one writer thread.

    The calling loop is ``append(p)...; token = flush(); sync(token)``: `flush` (cheap, under the caller's
    lock, where it also reads the marks the commit covers) hands the queued frames to the writer; `sync`
    (outside that lock) waits until they are written, then fsyncs. A write error is kept: the next
    append, flush or sync raises it, until :meth:`rotate` starts a new segment."""

    def __init__(self, folder: Path, fresh: bool, buffer_bytes: int = BUFFER_BYTES,
                 max_queued_bytes: int | None = None):
        if buffer_bytes < 1:
            raise ValueError(f"buffer_bytes: expected >= 1, got {buffer_bytes}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if fresh:
            for n in segments(self.folder):
                segment_path(self.folder, n).unlink()
        existing = segments(self.folder)
        self.segment = (existing[-1] + 1) if existing else 1
        self._fh: int | None = _open_segment(segment_path(self.folder, self.segment))
        self.buffer_bytes = buffer_bytes
        self.max_queued_bytes = max_queued_bytes if max_queued_bytes is not None else 4 * buffer_bytes
        self._cv = threading.Condition()  # guards everything below and orders appends, commits, rotations
        self._pending: list[bytes | memoryview] = []  # frames (header, payload, ...) not yet handed over
        self._pending_bytes = 0
        self._queue: deque[tuple[int, list[bytes | memoryview], int]] = deque()  # (fd, chunks, bytes) to write
        self._queued_bytes = 0  # handed over, not yet written
        self._handed = self._written = 0  # batches handed to the writer / written (or failed) by it
        self._error: OSError | None = None
        self._reported = False  # the caller has seen `_error` (an append, flush or sync raised it)
        self._closed = False
        self.bytes_written = 0
        self.writes = 0
        self.commits = 0
        self._writer = threading.Thread(target=self._write_loop, name="replay-log-writer", daemon=True)
        self._writer.start()

    def _check(self) -> None:
        if self._error is not None:
            self._reported = True
            raise self._error
        if self._fh is None:
            raise OSError(f"replay log segment {self.segment} could not be opened")

    def _hand_over(self) -> None:
        """Queue the pending frames for the writer (under the condition)."""
        if self._pending:
            self._queue.append((self._fh, self._pending, self._pending_bytes))
            self._queued_bytes += self._pending_bytes
            self._pending, self._pending_bytes = [], 0
            self._handed += 1
            self._cv.notify_all()

    def _drain(self) -> None:
        """Wait (under the condition) until the writer has done every batch handed over."""
        handed = self._handed
        while self._written < handed:
            self._cv.wait()

    def _write_loop(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if not self._queue:
                    return
                fd, chunks, size = self._queue[0]
                failed = self._error is not None
            error = None
            if not failed:  # after a failure nothing more goes into this segment: it ends torn
                try:
                    _write_all(fd, chunks, size)
                except OSError as exc:
                    error = exc
                except Exception as exc:  # a bug here must not leave a commit waiting for ever
                    log.exception("replay log writer failed")
                    error = OSError(f"replay log write failed: {exc!r}")
            with self._cv:
                self._queue.popleft()
                self._queued_bytes -= size
                self._written += 1
                if error is not None and self._error is None:
                    self._error = error
                elif not failed:
                    self.bytes_written += size
                    self.writes += 1
                self._cv.notify_all()

    def append(self, payload: bytes | memoryview) -> None:
        """Queue one frame (the caller keeps `payload` unchanged); raises a write error seen before."""
        header = _HEADER.pack(MAGIC, len(payload))
        with self._cv:
            self._check()
            self._pending += (header, payload) if len(payload) else (header,)
            self._pending_bytes += len(header) + len(payload)
            if self._pending_bytes >= self.buffer_bytes:
                self._hand_over()
                while self._queued_bytes > self.max_queued_bytes and self._error is None:
                    self._cv.wait()  # the disk is behind: hold ingest back rather than queue without bound

    def flush(self) -> tuple[int, int]:
        """Hand every frame appended so far to the writer; returns the token for :meth:`sync`."""
        with self._cv:
            self._check()
            self._hand_over()
            return self._handed, self._fh

    def sync(self, token: tuple[int, int]) -> None:
        """Wait until what :meth:`flush` handed over is written, then fsync it (outside the replay's lock:
        appends go on meanwhile). Raises the write error if a write failed: nothing may be called durable."""
        handed, fd = token
        with self._cv:
            while self._written < handed:
                self._cv.wait()
            self._check()
        os.fsync(fd)
        self.commits += 1

    def rotate(self) -> int:
        """Write and fsync the current segment, close it and start the next; returns its number.

        The next segment is started even when closing this one failed (a full disk): the caller's
        snapshot holds everything up to here. Raises the first OSError after switching, a failed write
        of the old segment among them unless an append, flush or sync raised it already."""
        with self._cv:
            self._hand_over()
            self._drain()
            error = self._error if not self._reported else None  # the old segment's: new one starts clean
            self._error, self._reported = None, False
            if self._fh is not None:
                try:
                    os.fsync(self._fh)
                except OSError as exc:
                    error = error or exc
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
        """Write what is queued, fsync, close; the writer thread ends. Raises a write error seen."""
        with self._cv:
            if self._closed:
                return
            self._hand_over()
            self._drain()
            self._closed = True
            self._cv.notify_all()
            error = self._error
            if self._fh is not None:
                try:
                    if error is None:
                        os.fsync(self._fh)
                finally:
                    os.close(self._fh)
                    self._fh = None
        self._writer.join()
        if error is not None:
            raise error
