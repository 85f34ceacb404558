"""Process observers: alive, spawned threads (the paper), progress (CPU time
advances: a deadlock detector that needs no change in the service) and an
optional memory bound. Fed with :class:`ProcessSample` records that the
process source (psutil, at the edge) takes once per tick."""

from __future__ import annotations

from dataclasses import dataclass

from ..model.types import Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, ObserverLogic, ms


@dataclass(frozen=True)
class ProcessSample:
    """One look at a service's process (all of its process group)."""

    pid: int
    alive: bool
    zombie: bool = False
    threads: int = 0
    cpu_s: float = 0.0  # user + system CPU time, children included
    rss_mb: float = 0.0


class ProcessObserver(ObserverLogic):
    #: every sample may change the state (a bound on its values)
    judges_samples = False

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.sample: ProcessSample | None = None
        self.sampled_at: float | None = None
        self.missing_since: float | None = None

    def feed(self, now: float, sample: ProcessSample | None) -> None:
        """``None``: no process found for the service."""
        if sample is None or not sample.alive or sample.zombie:
            if self.missing_since is None:
                self.missing_since = now
                self.due = 0.0
        else:
            self.missing_since = None
        if self.state is not OK or self.judges_samples:
            self.due = 0.0
        self._feed(now, sample)
        self.sample, self.sampled_at = sample, now

    def _feed(self, now: float, sample: ProcessSample | None) -> None:
        pass

    def _gone(self) -> tuple[ObserverState, str, float] | None:
        self.due = INF  # samples (input) change it; Progress sets its deadline
        if self.sampled_at is None:
            return UNKNOWN, "not sampled yet", self.started
        if self.missing_since is not None:
            s = self.sample
            what = "zombie" if s is not None and s.zombie else "no process"
            return VIOLATED, what, self.missing_since
        return None


class Alive(ProcessObserver):
    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        gone = self._gone()
        if gone is not None:
            return gone
        assert self.sample is not None
        return OK, f"pid {self.sample.pid}", now


class _Bound(ProcessObserver):
    """A sampled quantity must stay on one side of a bound."""

    judges_samples = True

    def _judge(self, sample: ProcessSample) -> tuple[bool, str]:
        raise NotImplementedError

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        gone = self._gone()
        if gone is not None:
            return gone
        assert self.sample is not None
        ok, detail = self._judge(self.sample)
        return (OK, detail, now) if ok else (VIOLATED, detail, self.sampled_at or now)


class Threads(_Bound):
    def __init__(self, spec: Observer) -> None:
        self.min = int(spec.params["min"])
        super().__init__(spec)

    def _judge(self, sample: ProcessSample) -> tuple[bool, str]:
        n = sample.threads
        if n < self.min:
            return False, f"{n} threads, expected at least {self.min}"
        return True, f"{n} threads"


class Progress(ProcessObserver):
    """CPU time must advance within ``within_ms``. A new pid (a restart)
    starts afresh."""

    def __init__(self, spec: Observer) -> None:
        self.within = float(spec.params["within_ms"]) / 1e3
        super().__init__(spec)

    def _reset(self, now: float) -> None:
        super()._reset(now)
        self.pid: int | None = None
        self.cpu = 0.0
        self.progress_at = now

    def _feed(self, now: float, sample: ProcessSample | None) -> None:
        if sample is None or not sample.alive:
            return
        if sample.pid != self.pid:
            self.pid, self.cpu, self.progress_at = sample.pid, sample.cpu_s, now
        elif sample.cpu_s > self.cpu:
            self.cpu, self.progress_at = sample.cpu_s, now

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        gone = self._gone()
        if gone is not None:
            return gone
        stalled = now - self.progress_at
        if stalled > self.within:
            return VIOLATED, f"no CPU progress for {ms(stalled)} (max {ms(self.within)})", \
                self.progress_at + self.within
        self.due = self.progress_at + self.within
        return OK, f"CPU {self.cpu:.2f} s", now


class Memory(_Bound):
    def __init__(self, spec: Observer) -> None:
        self.max_mb = float(spec.params["max_mb"])
        super().__init__(spec)

    def _judge(self, sample: ProcessSample) -> tuple[bool, str]:
        rss = sample.rss_mb
        if rss > self.max_mb:
            return False, f"{rss:.0f} MB resident (max {self.max_mb:g})"
        return True, f"{rss:.0f} MB resident"
