"""Appending whole entries to a file that must survive a full disk: the live recording and trajectory.

A write that fails (ENOSPC, EDQUOT, EIO) or goes short leaves the bytes not written, exactly, in memory; each later
entry, and :meth:`Appender.retry`, tries them again first, so the file only ever grows by the next bytes of the
entries in their order: never a dropped entry, never two interleaved. Once space comes back it catches up and the
file is complete, byte for byte. The failure is logged once when it starts and once when it is over. At
:meth:`Appender.close` whatever still cannot be written is given up and counted, and a half entry at the end of the
file is cut off, so the file ends with its last whole entry.

Memory: at most ``max_pending_bytes`` are held; entries beyond that are refused and counted as lost.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)

DEFAULT_MAX_PENDING_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class AppendStatus:
    """failures: write calls that failed; error: the first failure's reason; pending_bytes / pending_entries: not
    yet written; lost_entries: given up (refused over the memory cap, or still pending at close)."""

    path: Path
    entries: int
    failures: int
    error: str | None
    pending_bytes: int
    pending_entries: int
    lost_entries: int

    @property
    def complete(self) -> bool:
        return self.pending_entries == 0 and self.lost_entries == 0


class Appender:
    """Appends entries (bytes) to ``path``, thread-safe. ``write``: ``os.write`` where None (replaceable in
    tests)."""

    def __init__(self, path: str | Path, *, max_pending_bytes: int = DEFAULT_MAX_PENDING_BYTES,
                 write: Callable[[int, bytes | memoryview], int] | None = None) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        self._write = os.write if write is None else write
        self._max_pending = max_pending_bytes
        self._lock = threading.Lock()
        self._pending = bytearray()
        self._ends: deque[int] = deque()  # per pending entry, its end as an offset into the bytes still to write
        self._offset = os.fstat(self._fd).st_size  # file size: the appended bytes go here
        self._whole = self._offset  # file size up to the end of the last whole entry written
        self.entries = 0
        self._failures = 0
        self._error: str | None = None
        self._failing = False
        self._lost = 0
        self._warned_cap = False

    @property
    def fd(self) -> int:
        return self._fd

    def append(self, data: bytes) -> bool:
        """Queue one whole entry and write what is queued. True when everything is on the file now."""
        with self._lock:
            if len(self._pending) + len(data) > self._max_pending and self._pending:
                self._lost += 1
                if not self._warned_cap:
                    self._warned_cap = True
                    log.error("%s: %d bytes wait for the disk already; refusing further entries (counted as lost)",
                              self.path, len(self._pending))
                return self._drain()
            self.entries += 1
            self._pending += data
            self._ends.append(len(self._pending))
            return self._drain()

    def retry(self) -> bool:
        """Write what is queued, if anything. True when everything is on the file now."""
        with self._lock:
            return self._drain()

    def _drain(self) -> bool:
        written = 0
        view = memoryview(self._pending)
        try:
            while written < len(view):
                try:
                    n = self._write(self._fd, view[written:])
                except OSError as exc:
                    self._fail(exc)
                    break
                if n <= 0:  # never from a regular file; guards against looping on a broken writer
                    self._fail(OSError(0, "wrote nothing"))
                    break
                written += n
        finally:
            view.release()
        if written:
            self._commit(written)
        if not self._pending and self._failing:
            self._failing = False
            log.warning("%s: writing again; everything held in memory is now written", self.path)
        return not self._pending

    def _commit(self, written: int) -> None:
        del self._pending[:written]
        self._offset += written
        ends = self._ends
        while ends and ends[0] <= written:
            self._whole = self._offset - written + ends.popleft()
        for i in range(len(ends)):
            ends[i] -= written

    def _fail(self, exc: OSError) -> None:
        self._failures += 1
        if self._error is None:
            self._error = exc.strerror or str(exc)
        if not self._failing:
            self._failing = True
            log.error("%s: cannot write (%s); keeping the unwritten entries in memory and retrying with every new "
                      "one", self.path, exc.strerror or exc)

    def sync(self) -> None:
        """fsync; a failure (the disk full or gone) is counted and logged as a write failure, never raised."""
        try:
            os.fsync(self._fd)
        except OSError as exc:
            with self._lock:
                self._fail(exc)

    def status(self) -> AppendStatus:
        with self._lock:
            return self._status_locked()

    def close(self) -> AppendStatus:
        """Write what can be written, fsync, and close. What is still pending is lost (counted); a half entry at
        the end of the file is cut off. Never raises for the disk."""
        with self._lock:
            if self._fd < 0:
                return self._status_locked()
            self._drain()
            if self._pending:
                self._lost += len(self._ends)
                log.error("%s: %d entries (%d bytes) could not be written and are lost", self.path, len(self._ends),
                          len(self._pending))
                self._pending.clear()
                self._ends.clear()
                if self._offset > self._whole:
                    try:
                        os.ftruncate(self._fd, self._whole)  # frees space: needs none
                    except OSError as exc:
                        log.error("%s: cannot cut off the half entry at its end (%s)", self.path, exc.strerror)
            try:
                os.fsync(self._fd)
            except OSError as exc:
                self._fail(exc)
            os.close(self._fd)
            self._fd = -1
            return self._status_locked()

    def _status_locked(self) -> AppendStatus:
        return AppendStatus(self.path, self.entries, self._failures, self._error, len(self._pending),
                            len(self._ends), self._lost)
