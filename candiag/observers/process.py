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
    #: a sample may change the state by its values (a bound on them): one
    #: outside the bound brings ``due`` back (:meth:`_within`)
    judges_samples = False

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.sample: ProcessSample | None = None
        self.sampled_at: float | None = None
        self.missing_since: float | None = None

    def feed(self, now: float, sample: ProcessSample | None) -> None:
        """``None``: no process found for the service. The sample it holds,
        fed again while it is ok (the process source returns an alive-only
        service's last sample between full reads), changes nothing: it is
        passed over, ``sampled_at`` too, which only a bound's violation
        reads (``judges_samples``)."""
        if sample is self.sample and self.state is OK and not self.judges_samples:
            return
        self._update(now, sample)

    def _update(self, now: float, sample: ProcessSample | None) -> None:
        """What a sample changes (:meth:`feed`, once it was not passed over)."""
        if sample is None or not sample.alive or sample.zombie:
            if self.missing_since is None:
                self.missing_since = now
                self.due = 0.0
        else:
            self.missing_since = None
            if self.judges_samples and not self._within(sample):
                self.due = 0.0
        if self.state is not OK:
            self.due = 0.0
        self._feed(now, sample)
        self.sample, self.sampled_at = sample, now

    def _feed(self, now: float, sample: ProcessSample | None) -> None:
        pass

    def _within(self, sample: ProcessSample) -> bool:
        """A live process's sample keeps the bound (``judges_samples``)."""
        return True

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
    """A sampled quantity must stay on one side of a bound. While it is ok,
    a sample within the bound changes nothing: only one outside is
    evaluated (the demo's ``motion_threads`` was evaluated at every sample
    before)."""

    judges_samples = True

    def _within(self, sample: ProcessSample) -> bool:
        raise NotImplementedError

    def _describe(self, sample: ProcessSample) -> str:
        raise NotImplementedError

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        gone = self._gone()
        if gone is not None:
            return gone
        sample = self.sample
        assert sample is not None
        detail = self._describe(sample)
        return (OK, detail, now) if self._within(sample) else \
            (VIOLATED, detail, self.sampled_at or now)


class Threads(_Bound):
    def __init__(self, spec: Observer) -> None:
        self.min = int(spec.params["min"])
        super().__init__(spec)

    def _within(self, sample: ProcessSample) -> bool:
        return sample.threads >= self.min

    def _describe(self, sample: ProcessSample) -> str:
        n = sample.threads
        if n < self.min:
            return f"{n} threads, expected at least {self.min}"
        return f"{n} threads"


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
        else:
            return
        if self.state is OK and self.missing_since is None:  # nothing changes until it stalls
            self.due = self.progress_at + self.within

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

    def _within(self, sample: ProcessSample) -> bool:
        return sample.rss_mb <= self.max_mb

    def _describe(self, sample: ProcessSample) -> str:
        rss = sample.rss_mb
        if rss > self.max_mb:
            return f"{rss:.0f} MB resident (max {self.max_mb:g})"
        return f"{rss:.0f} MB resident"
