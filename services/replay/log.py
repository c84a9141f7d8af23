"""The replay's append-only log: accepted transition messages, group-committed, replayed on restart.

Segments ``log-<n>.bin`` hold frames ``b"MACL" + <u32 length> + payload`` (the payload is the
transitions message as it arrived; its arrays carry their own CRC-32). An append copies the frame into a
staging buffer in memory; a writer thread of the log writes each staging buffer with one ``pwrite``
(without the GIL) once ``buffer_bytes`` have been appended, and at each group commit
(:meth:`ReplayLog.flush` then :meth:`ReplayLog.sync`, about once a second), which returns only once
every frame appended before the flush is written and fsync'ed. So ingest never waits on the disk
(unless the writer falls ``max_queued_bytes`` behind), and what the replay calls durable is on disk:
a kill -9 loses only frames no commit has reported. A snapshot rotates to a new segment and records
it: recovery loads the snapshot, then reads the segments from there on. A torn last frame (a kill in
the middle of a write) ends its segment's replay.

Where the file system allows it the segments are written around the page cache (``O_DIRECT``): the disk
reads the staging buffer itself, so the kernel neither copies the bytes into its cache nor writes them back
later. That costs a seventh of the CPU a buffered write does (a gigabyte on this project's machine: 0.21 s
of system time against 1.42 s), and at a flood of transitions that CPU is what the log takes from ingest.
Direct writes are whole ``BLOCK`` bytes at block offsets: a commit writes the last block padded with
zeros, and the next write starts again at that block, so a segment may end in zeros (read as its end).
Where ``O_DIRECT`` is refused (tmpfs, some overlay file systems) the same buffers are written buffered.
"""

from __future__ import annotations

import errno
import logging
import mmap
import os
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

from common.persist import fsync_dir

log = logging.getLogger(__name__)

MAGIC = b"MACL"
_HEADER = struct.Struct("<4sI")
_SEGMENT_RE = re.compile(r"log-(\d{8})\.bin")
MAX_FRAME = 256 << 20
# Appended frames are written once they pass this (and at every commit). In `mac bench`'s burst 8 MiB writes kept
# 0.72 of the ingest without the log, 32 MiB 0.85 (this machine's disk: 270-430 MB/s direct).
BUFFER_BYTES = 32 << 20
BLOCK = 4096  # direct writes: alignment of the buffer's address, the write's length and its file offset
_ZERO_BLOCK = mmap.mmap(-1, BLOCK)  # page-aligned zeros: the probe write of a direct segment
_POOL = 4  # staging buffers kept for reuse (one written, one filling, the commit's copy)

def _round_up(n: int) -> int:
    """`n` rounded up to whole blocks."""
    return -(-n // BLOCK) * BLOCK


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
            if data[pos] == 0 and not data[pos:].strip(b"\0"):
                break  # a direct segment's padding after its last commit: the end, not a tear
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


def _open_segment(path: Path, direct: bool) -> tuple[int, bool]:
    """Open (create) a segment and fsync its folder: after a power cut the new name is still there, so the
    frames group-committed into it (and called durable) are found by recovery. `direct`: try ``O_DIRECT``
    (probed with one block written and cut off again); returns the descriptor and whether it is direct."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC
    fd = None
    if direct and hasattr(os, "O_DIRECT"):
        try:
            fd = os.open(path, flags | os.O_DIRECT, 0o644)
            os.pwrite(fd, _ZERO_BLOCK, 0)
            os.ftruncate(fd, 0)
        except OSError as exc:  # refused (tmpfs: EINVAL), or the probe failed (a full disk): buffered, and the
            if fd is not None:  # log's own write errors take it from there; the next segment probes again
                os.close(fd)
                fd = None
            how = log.info if exc.errno in (errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP) else log.warning
            how("replay log: no direct writes to %s (%s); writing through the page cache", path.name, exc)
    direct = fd is not None
    if fd is None:
        fd = os.open(path, flags, 0o644)
    try:
        fsync_dir(path.parent)
    except OSError:
        os.close(fd)
        raise
    return fd, direct


def _write_all(fd: int, data: memoryview, offset: int, direct: bool) -> None:
    """Write `data` (not empty) at `offset` of `fd`, going on after a partial write; a full disk raises
    (ENOSPC) and leaves the last frame torn. A direct write cut short is an error (the rest of it could not
    be aligned): what the disk answers when it fills."""
    done = 0
    while done < len(data):
        n = os.pwrite(fd, data[done:], offset + done)
        if n <= 0 or (direct and n < len(data) - done):
            raise OSError(errno.ENOSPC if n > 0 else errno.EIO,
                          f"replay log: pwrite wrote {done + max(n, 0)} of {len(data)} bytes")
        done += n


class _Staging:
    """A page-aligned buffer of frames bound for `offset` of a segment: bytes ``[0, used)`` hold data,
    ``[0, fresh)`` of it already written once (the block a commit padded, copied to write it again)."""

    __slots__ = ("mem", "view", "used", "fresh", "offset")

    def __init__(self, capacity: int):
        self.mem = mmap.mmap(-1, capacity)
        self.view = memoryview(self.mem)
        self.used = self.fresh = self.offset = 0


class ReplayLog:
    """Appends and commits from any thread (the replay calls them under its lock); one writer thread.

    The calling loop is ``append(p)...; token = flush(); sync(token)``: `flush` (cheap, under the caller's
    lock, where it also reads the marks the commit covers) hands the staged frames to the writer; `sync`
    (outside that lock) waits until they are written, then fsyncs. A write error is kept: the next
    append, flush or sync raises it, until :meth:`rotate` starts a new segment."""

    def __init__(self, folder: Path, fresh: bool, buffer_bytes: int = BUFFER_BYTES,
                 max_queued_bytes: int | None = None, direct: bool = True):
        if buffer_bytes < 1:
            raise ValueError(f"buffer_bytes: expected >= 1, got {buffer_bytes}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if fresh:
            for n in segments(self.folder):
                segment_path(self.folder, n).unlink()
        existing = segments(self.folder)
        self.segment = (existing[-1] + 1) if existing else 1
        self.want_direct = direct
        self._fh: int | None
        self._fh, self.direct = _open_segment(segment_path(self.folder, self.segment), direct)
        self.buffer_bytes = buffer_bytes
        self._capacity = _round_up(buffer_bytes + BLOCK)  # room for a commit's copied block
        self.max_queued_bytes = max_queued_bytes if max_queued_bytes is not None else 2 * buffer_bytes
        self._cv = threading.Condition()  # guards everything below and orders appends, commits, rotations
        self._free: list[_Staging] = []
        self._cur = self._staging(0)  # frames not yet handed over, bound for the current segment
        # (fd, buffer, bytes to write from its start, new bytes among them) handed to the writer
        self._queue: deque[tuple[int, _Staging, int, int]] = deque()
        self._queued_bytes = 0  # handed over, not yet written
        self._handed = self._written = 0  # batches handed to the writer / written (or failed) by it
        self._error: OSError | None = None
        self._reported = False  # the caller has seen `_error` (an append, flush or sync raised it)
        self._closed = False
        self._syncing = 0  # syncs fsyncing the segment's file: it is closed only after them
        self._failed_segments: dict[int, OSError] = {}  # segments (the last few) a write or their close failed
        self.bytes_written = 0  # frame bytes written (a block written again at a commit counts once)
        self.writes = 0
        self.commits = 0
        self.wait_s = 0.0  # time appends were held back because the writer was max_queued_bytes behind
        self._writer = threading.Thread(target=self._write_loop, name="replay-log-writer", daemon=True)
        self._writer.start()

    def _check(self) -> None:
        if self._error is not None:
            self._reported = True
            raise self._error
        if self._fh is None:
            raise OSError(f"replay log segment {self.segment} could not be opened")

    def _staging(self, offset: int) -> _Staging:
        buf = self._free.pop() if self._free else _Staging(self._capacity)
        buf.used = buf.fresh = 0
        buf.offset = offset
        return buf

    def _recycle(self, buf: _Staging) -> None:
        """Keep a buffer no write holds any more for reuse (under the condition)."""
        if len(self._free) < _POOL:
            self._free.append(buf)

    def _end_segment(self) -> None:
        """Cut a direct segment's last padding off and fsync it (under the condition, nothing unwritten)."""
        if self.direct:
            os.ftruncate(self._fh, self._segment_bytes())
        os.fsync(self._fh)

    def _hand_over(self) -> None:
        """Queue the current buffer's new frames for the writer (under the condition). A direct segment is
        written in whole blocks: the last one padded with zeros, and copied to the next buffer's start so
        that the next write goes on from that block."""
        cur = self._cur
        if cur.used == cur.fresh:
            return
        if self.direct:
            size = _round_up(cur.used)
            cur.mem[cur.used:size] = bytes(size - cur.used)
            keep = cur.used % BLOCK
        else:
            size, keep = cur.used, 0
        nxt = self._staging(cur.offset + cur.used - keep)
        if keep:
            nxt.mem[:keep] = cur.mem[cur.used - keep:cur.used]
            nxt.used = nxt.fresh = keep
        self._queue.append((self._fh, cur, size, cur.used - cur.fresh))
        self._queued_bytes += size
        self._cur = nxt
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
                fd, buf, size, new = self._queue[0]
                failed = self._error is not None
                direct = self.direct
            error = None
            if not failed:  # after a failure nothing more goes into this segment: it ends torn
                try:
                    _write_all(fd, buf.view[:size], buf.offset, direct)
                except OSError as exc:
                    error = exc
                except Exception as exc:  # a bug here must not leave a commit waiting for ever
                    log.exception("replay log writer failed")
                    error = OSError(f"replay log write failed: {exc!r}")
            with self._cv:
                self._queue.popleft()
                self._queued_bytes -= size
                self._written += 1
                self._recycle(buf)
                if error is not None and self._error is None:
                    self._error = error
                elif not failed:
                    self.bytes_written += new
                    self.writes += 1
                self._cv.notify_all()

    def _stage(self, data: bytes | memoryview) -> None:
        """Copy `data` into the staging buffers (under the condition), handing each full one over."""
        view = memoryview(data).cast("B")
        pos = 0
        while pos < len(view):
            cur = self._cur
            n = min(len(view) - pos, self._capacity - cur.used)
            cur.mem[cur.used:cur.used + n] = view[pos:pos + n]
            cur.used += n
            pos += n
            if cur.used == self._capacity:
                self._hand_over()

    def append(self, payload: bytes | memoryview) -> None:
        """Stage one frame (copied: the caller may reuse `payload`); raises a write error seen before."""
        header = _HEADER.pack(MAGIC, len(payload))
        with self._cv:
            self._check()
            handed = self._handed
            self._stage(header)
            self._stage(payload)
            if self._cur.used - self._cur.fresh >= self.buffer_bytes:
                self._hand_over()
            if self._handed != handed and self._queued_bytes > self.max_queued_bytes:
                t0 = time.monotonic()
                while self._queued_bytes > self.max_queued_bytes and self._error is None:
                    self._cv.wait()  # the disk is behind: hold ingest back rather than queue without bound
                self.wait_s += time.monotonic() - t0

    def _segment_bytes(self) -> int:
        """Bytes of frames in the current segment (under the condition, with nothing handed over unwritten)."""
        return self._cur.offset + self._cur.used

    def flush(self) -> tuple[int, int]:
        """Hand every frame appended so far to the writer; returns the token for :meth:`sync`."""
        with self._cv:
            self._check()
            self._hand_over()
            return self._handed, self.segment

    def sync(self, token: tuple[int, int]) -> None:
        """Wait until what :meth:`flush` handed over is written, then fsync it (outside the replay's lock:
        appends go on meanwhile). Raises the write error if a write failed: nothing may be called durable.
        A rotation since the flush (a snapshot) wrote and fsync'ed it already, and closed that file (or failed
        to: then that failure is raised)."""
        handed, segment = token
        with self._cv:
            while self._written < handed:
                self._cv.wait()
            self._check()
            rotated = segment != self.segment  # since the flush: written and fsync'ed then, unless that failed
            if rotated and segment in self._failed_segments:
                raise self._failed_segments[segment]
            if not rotated:
                fd, self._syncing = self._fh, self._syncing + 1
        if not rotated:
            try:
                os.fsync(fd)
            finally:
                with self._cv:
                    self._syncing -= 1
                    self._cv.notify_all()
        self.commits += 1

    def _close_segment(self) -> None:
        """Close the segment's file once no :meth:`sync` is fsyncing it (under the condition)."""
        while self._syncing:
            self._cv.wait()
        os.close(self._fh)

    def rotate(self) -> int:
        """Write and fsync the current segment, close it and start the next; returns its number.

        The next segment is started even when closing this one failed (a full disk): the caller's
        snapshot holds everything up to here. Raises the first OSError after switching, a failed write
        of the old segment among them unless an append, flush or sync raised it already."""
        with self._cv:
            if self._closed:
                raise OSError(errno.EBADF, "replay log: rotate after close")
            self._hand_over()
            self._drain()
            error = self._error if not self._reported else None  # the old segment's: new one starts clean
            failed = self._error  # seen by a caller or not: a commit flushed before this must not pass
            self._error, self._reported = None, False
            if self._fh is not None:
                try:
                    if failed is not None:  # the segment ends torn where the failed write left it
                        os.fsync(self._fh)
                    else:
                        self._end_segment()
                except OSError as exc:
                    error = error or exc
                    failed = failed or exc
                self._close_segment()
            if failed is not None:
                self._failed_segments[self.segment] = failed
                for old in [n for n in self._failed_segments if n < self.segment - 16]:
                    del self._failed_segments[old]
            self.segment += 1
            self._recycle(self._cur)
            self._cur = self._staging(0)
            try:
                self._fh, self.direct = _open_segment(segment_path(self.folder, self.segment), self.want_direct)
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
                        self._end_segment()
                finally:
                    self._close_segment()
                    self._fh = None
        self._writer.join()
        if error is not None:
            raise error
