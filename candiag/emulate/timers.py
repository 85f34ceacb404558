"""The timers of an emulated node: named periodic jobs on one thread.

:meth:`Timers.run_due` is the whole timing logic and takes the time as an
argument, so tests step it with a fake clock and no thread; :meth:`start`
runs it on a thread of its own that sleeps until the next deadline.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

logger = logging.getLogger(__name__)

Clock = Callable[[], float]

#: At most this many catch-up runs of one job in one step (a stalled thread
#: must not turn into an unbounded burst).
MAX_CATCH_UP = 64


@dataclass
class _Job:
    period_s: float
    due: float
    action: Callable[[], None]
    catch_up: bool


class Timers:
    """Periodic jobs by key. A job re-armed under the same key replaces the
    old one (that is how a heartbeat is re-timed).

    ``catch_up=False`` (heartbeats, event timers): after a late wake-up the
    job runs once and the next run is one period from now. ``catch_up=True``
    (a babbling node): the missed runs are made up, up to
    :data:`MAX_CATCH_UP` a step, so the average rate holds even though the
    thread wakes at a coarser granularity than the period."""

    def __init__(self, clock: Clock = time.monotonic, name: str = "timers") -> None:
        self._clock = clock
        self._name = name
        self._jobs: dict[str, _Job] = {}
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stopping = False

    # -- jobs ---------------------------------------------------------------
    def every(
        self,
        key: str,
        period_s: float,
        action: Callable[[], None],
        *,
        first_in_s: float | None = None,
        catch_up: bool = False,
    ) -> None:
        """Run ``action`` every ``period_s``, the first time after
        ``first_in_s`` (default: one period)."""
        if period_s <= 0:
            raise ValueError(f"period must be positive, got {period_s}")
        delay = period_s if first_in_s is None else first_in_s
        with self._cond:
            self._jobs[key] = _Job(period_s, self._clock() + delay, action, catch_up)
            self._cond.notify()

    def cancel(self, key: str) -> None:
        with self._cond:
            self._jobs.pop(key, None)
            self._cond.notify()

    def cancel_prefix(self, prefix: str) -> None:
        with self._cond:
            for key in [k for k in self._jobs if k.startswith(prefix)]:
                del self._jobs[key]
            self._cond.notify()

    def keys(self) -> list[str]:
        with self._cond:
            return sorted(self._jobs)

    def period(self, key: str) -> float | None:
        with self._cond:
            job = self._jobs.get(key)
            return job.period_s if job else None

    # -- the step -------------------------------------------------------------
    def run_due(self, now: float) -> float | None:
        """Run every job due at ``now``; return the next deadline (None when
        there are no jobs). Actions run outside the lock, so they may arm
        and cancel jobs."""
        due: list[tuple[str, _Job]] = []
        with self._cond:
            for key, job in self._jobs.items():
                runs = 0
                while job.due <= now and runs < MAX_CATCH_UP:
                    due.append((key, job))
                    runs += 1
                    job.due += job.period_s
                    if not job.catch_up:
                        break
                if job.due <= now:
                    job.due = now + job.period_s
        for key, job in due:
            try:
                job.action()
            except Exception:  # a broken job must not kill the thread, nor flood the log
                logger.exception("timer job failed: timers=%s job=%s (cancelled)", self._name, key)
                with self._cond:
                    if self._jobs.get(key) is job:
                        del self._jobs[key]
        with self._cond:
            return min((j.due for j in self._jobs.values()), default=None)

    # -- the thread -------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and wait for it; jobs stay armed."""
        thread = self._thread
        if thread is None:
            return
        with self._cond:
            self._stopping = True
            self._cond.notify()
        thread.join(timeout_s)
        if thread.is_alive():
            logger.error("timer thread did not stop: timers=%s", self._name)
        self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._stopping:
                    return
            self.run_due(self._clock())
            with self._cond:
                if self._stopping:
                    return
                # the deadline is read under the lock that every() takes, so
                # a job armed meanwhile cannot be slept past
                deadline = min((j.due for j in self._jobs.values()), default=None)
                if deadline is None:
                    self._cond.wait()
                else:
                    wait_s = deadline - self._clock()
                    if wait_s > 0:
                        self._cond.wait(wait_s)
