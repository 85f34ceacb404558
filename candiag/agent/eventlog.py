"""The agent's event log: append-only JSON lines, one per detection,
diagnosis, plan, step and outcome, written through to the file before the
event counts as reported (an agent killed at any moment loses nothing it
reported)."""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any, Iterator

logger = logging.getLogger(__name__)


class EventLog:
    def __init__(self, path: str | Path, *, fsync: bool = True,
                 wall: Any = time.time, clock: Any = time.monotonic) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o640)
        size = os.fstat(self._fd).st_size
        if size and os.pread(self._fd, 1, size - 1) != b"\n":
            os.write(self._fd, b"\n")  # end a line torn by a kill: the next record stays whole
        self._fsync = fsync
        self._wall, self._clock = wall, clock
        self._lock = threading.Lock()
        self.count = 0

    def append(self, event: str, fields: dict) -> dict:
        record = {"wall": round(self._wall(), 6), "t": round(self._clock(), 6), "event": event, **fields}
        line = (json.dumps(record, default=str, separators=(",", ":")) + "\n").encode()
        with self._lock:
            os.write(self._fd, line)  # O_APPEND: one write per line, never interleaved
            if self._fsync:
                os.fsync(self._fd)
            self.count += 1
        return record

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1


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
