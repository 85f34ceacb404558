"""The agent's event log: append-only JSON lines, one per detection,
diagnosis, plan, step and outcome, written through to the file before the
event counts as reported (an agent killed at any moment loses nothing it
reported).

A log that cannot be written (a full file system: ENOSPC, or EIO, EDQUOT,
...), or not even opened, never stops the agent: the records it could not write wait in a
bounded ring (the oldest dropped past :attr:`EventLog.ring_size`, and
counted), every append tries again (at most once a ``retry_s``, and
:meth:`EventLog.retry` from the agent's loop when nothing else is
appended), and once the file takes them again they are written in their
order, followed by an ``event log recovered`` record. Only whole lines
reach the file: a write that stopped short is cut back off. Log lines:
``event log failed: path=... error=... pending=N`` (ERROR, once per
failure) and ``event log recovered: path=... written=N dropped=M``.

A path that another user could swap (a link at it, a directory on the way
writable by others without the sticky bit: :func:`candiag.paths.check_path`)
is refused at once with a :class:`CandiagError`; the file is only ever
opened with ``O_NOFOLLOW``.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Iterator

from ..paths import check_path, make_dirs, open_append

logger = logging.getLogger(__name__)

#: records kept in memory at most while the log cannot be written
RING_SIZE = 10_000


class EventLog:
    def __init__(self, path: str | Path, *, fsync: bool = True,
                 wall: Any = time.time, clock: Any = time.monotonic,
                 ring_size: int = RING_SIZE, retry_s: float = 1.0) -> None:
        self.path = check_path(path, "event log")
        self._fsync = fsync
        self._wall, self._clock = wall, clock
        self._lock = threading.Lock()
        #: records reported (written or waiting in the ring)
        self.count = 0
        self.ring_size, self.retry_s = ring_size, retry_s
        self._pending: deque[bytes] = deque()
        self.dropped = 0  # records lost from a full ring (since the last recovery)
        #: why the log cannot be written now (None: it can)
        self.error: str | None = None
        self._failed_wall: float | None = None
        self._next_try = -float("inf")
        self._fd = -1
        self._closed = False
        self._torn = False
        try:
            self._open()
        except OSError as exc:  # (a file system full or read-only): the ring takes the records
            self._failed(exc)

    def _open(self) -> None:
        make_dirs(self.path.parent)
        fd = open_append(self.path, read=True)
        try:
            size = os.fstat(fd).st_size
            # end a line torn by a kill, so the next record stays whole (with
            # the next record, if the file system takes nothing now)
            self._torn = bool(size) and os.pread(fd, 1, size - 1) != b"\n"
        except OSError:
            os.close(fd)
            raise
        self._fd = fd

    @property
    def pending(self) -> int:
        """Records waiting in the ring for the file to take them."""
        return len(self._pending)

    def append(self, event: str, fields: dict) -> dict:
        """Record ``event``; never raises for a file that cannot be written
        (the record waits in the ring, see the module's docstring)."""
        record = {"wall": round(self._wall(), 6), "t": round(self._clock(), 6), "event": event, **fields}
        line = (json.dumps(record, default=str, separators=(",", ":")) + "\n").encode()
        with self._lock:
            self.count += 1
            if self._pending or self._fd < 0:
                self._keep(line)
                self._drain(self._clock())
            elif not self._write(line):
                self._keep(line)
        return record

    def retry(self) -> bool:
        """Write what waits in the ring, if ``retry_s`` has passed since the
        last try; whether nothing waits any more."""
        with self._lock:
            if self._pending:
                self._drain(self._clock())
            return not self._pending

    def status(self) -> dict:
        """For the health report: ``ok``, ``error``, ``pending``, ``dropped``
        (without the lock: a write stuck in a failing disk must not hold
        ``candiag status``)."""
        error = self.error
        return {"ok": error is None, "error": error, "pending": len(self._pending),
                "dropped": self.dropped}

    def close(self) -> None:
        with self._lock:
            if self._pending:
                self._next_try = -float("inf")
                self._drain(self._clock())
            if self._pending:
                logger.error("event log lost: path=%s records=%d error=%s", self.path,
                             len(self._pending), self.error)
            self._closed = True
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1

    # -- under the lock ---------------------------------------------------------
    def _keep(self, line: bytes) -> None:
        if len(self._pending) >= self.ring_size:
            self._pending.popleft()
            self.dropped += 1
        self._pending.append(line)

    def _drain(self, now: float) -> None:
        if now < self._next_try or self._closed:
            return
        if self._fd < 0:
            try:
                self._open()
            except OSError as exc:
                self._failed(exc)
                return
        written = 0
        while self._pending:
            if not self._write(self._pending[0]):
                return
            self._pending.popleft()
            written += 1
        recovered = {"wall": round(self._wall(), 6), "t": round(now, 6),
                     "event": "event log recovered", "written": written, "dropped": self.dropped,
                     "failed_wall": self._failed_wall}
        logger.warning("event log recovered: path=%s written=%d dropped=%d", self.path, written,
                       self.dropped)
        self.dropped = 0
        line = (json.dumps(recovered, separators=(",", ":")) + "\n").encode()
        if not self._write(line):
            self._keep(line)

    def _write(self, line: bytes) -> bool:
        """``line`` whole into the file, or nothing of it (a short write is
        cut off again); whether it was written."""
        data = b"\n" + line if self._torn else line
        try:
            size = os.fstat(self._fd).st_size
        except OSError as exc:
            return self._failed(exc)
        try:
            # O_APPEND: one write per line, never interleaved
            done = os.write(self._fd, data)
            if done != len(data):
                raise OSError(f"short write: {done} of {len(data)} bytes")
            if self._fsync:
                os.fsync(self._fd)
        except OSError as exc:
            try:
                os.ftruncate(self._fd, size)  # only whole lines: cut off what got in
            except OSError:
                logger.debug("event log: cannot cut a short write off: path=%s", self.path,
                             exc_info=True)
            try:
                self._torn = os.fstat(self._fd).st_size != size or self._torn
            except OSError:
                self._torn = True
            return self._failed(exc)
        self._torn = False
        self.error = None
        return True

    def _failed(self, exc: OSError) -> bool:
        if self.error is None:
            self.error = exc.strerror or str(exc)
            self._failed_wall = round(self._wall(), 6)
            logger.error("event log failed: path=%s error=%s pending=%d", self.path, self.error,
                         len(self._pending) + 1)
        self._next_try = self._clock() + self.retry_s
        return False


def read_events(path: str | Path) -> Iterator[dict]:
    """Every intact record; a torn line (a kill mid-write) or any other
    that is not a JSON object is skipped, and the skipped ones are logged
    (``event log: unreadable lines skipped: path=... lines=N first=L``)."""
    skipped: list[int] = []
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for number, line in enumerate(f, 1):
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    record = None
                if isinstance(record, dict):
                    yield record
                elif line.strip():
                    skipped.append(number)
    except FileNotFoundError:
        return
    if skipped:
        logger.warning("event log: unreadable lines skipped: path=%s lines=%d first=%d",
                       path, len(skipped), skipped[0])


def repair_history(path: str | Path, now_wall: float, now_mono: float,
                   window_s: float = 24 * 3600) -> dict[str, list[float]]:
    """Repair times per component from an earlier run's log, on this run's
    monotonic clock, so the rate limit survives a restart of the agent."""
    history: dict[str, list[float]] = {}
    for record in read_events(path):
        if record.get("event") != "plan" or record.get("dry_run"):
            continue
        age = now_wall - float(record.get("wall", 0.0))
        if age < 0 or age > window_s:
            continue
        for comp in record.get("restart", []):
            history.setdefault(comp, []).append(now_mono - age)
    for times in history.values():
        times.sort()
    return history
