"""The paper's timing observers and their bus twins: periodic production
(events, frames), conditional production (e1 within n ms after e2), periodic
method calls (a call at least every n ms, each answered within m ms)."""

from __future__ import annotations

from collections import OrderedDict
from typing import Hashable

from ..model.types import Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, ObserverLogic, ms
from .gaps import GapStats

#: weight of the newest gap in the babbling detector's moving average
_EWMA = 0.3
#: pending triggers or calls kept at most (a babbling trigger must not grow memory)
MAX_PENDING = 1024


def _drop_older(pending: "OrderedDict[Hashable, float]", than: float) -> None:
    """A later request was answered: earlier ones still pending were lost on
    the way (a message dropped during a reconnect), not left unanswered by a
    stuck server; they must not hold the observer violated for ever."""
    while pending:
        key, sent = next(iter(pending.items()))
        if sent >= than:  # sent at the same time: a concurrent request, keep it
            break
        del pending[key]


class Periodic(ObserverLogic):
    """Something must be seen at least every ``max_gap_ms``; optionally not
    faster than ``min_gap_ms`` on average (a babbling producer) and always
    with the expected ``dlc``."""

    def __init__(self, spec: Observer, what: str = "event") -> None:
        super().__init__(spec)
        p = spec.params
        self.max_gap = float(p["max_gap_ms"]) / 1e3
        self.min_gap = float(p["min_gap_ms"]) / 1e3 if p.get("min_gap_ms") else None
        self.dlc = p.get("dlc")
        self.what = what
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.last: float | None = None
        self._gap_from: float | None = None  # None after a clock jump: no gap across it
        self.count = 0
        self.gap_stats = GapStats()
        self.ewma: float | None = None
        self.bad_dlc: int | None = None
        self.bad_dlc_count = 0

    def feed(self, now: float, dlc: int | None = None) -> None:
        since = self._gap_from
        if since is not None:
            gap = now - since
            self.gap_stats.add(gap)
            if self.min_gap is not None:
                self.ewma = gap if self.ewma is None else self.ewma + _EWMA * (gap - self.ewma)
        self.last = self._gap_from = now
        self.count += 1
        if self.dlc is not None and dlc is not None:
            if dlc != self.dlc:
                self.bad_dlc = dlc
                self.bad_dlc_count += 1
                self.due = 0.0
            elif self.bad_dlc is not None:
                self.bad_dlc = None
                self.due = 0.0
        if self.state is not OK or (self.ewma is not None and self.ewma < self.min_gap):  # type: ignore[operator]
            self.due = 0.0

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        last = self.last
        if last is None:
            deadline = self.started + self.max_gap
            if now >= deadline:
                self.due = INF  # until the first one comes
                return VIOLATED, f"no {self.what} within {ms(self.max_gap)}", deadline
            self.due = deadline
            return UNKNOWN, f"waiting for the first {self.what}", now
        if now - last > self.max_gap:
            self.due = INF
            return VIOLATED, f"no {self.what} for {ms(now - last)} (max {ms(self.max_gap)})", last + self.max_gap
        # babbling and a wrong DLC end only with input (which resets due)
        self.due = last + self.max_gap
        if self.min_gap is not None and self.ewma is not None and self.count >= 4 \
                and self.ewma < self.min_gap:
            return VIOLATED, f"babbling: gaps of {ms(self.ewma)} (min {ms(self.min_gap)})", last
        if self.bad_dlc is not None:
            return VIOLATED, f"DLC {self.bad_dlc}, expected {self.dlc}", last
        return OK, f"last {ms(now - last)} ago", last

    def resync(self) -> None:
        """The clock jumped (a replayed log's timestamp went backwards or
        was unreadable): the next input is seen, but no gap is measured
        across the jump, neither for the statistics nor for babbling."""
        self._gap_from = None

    @property
    def gap_min(self) -> float:
        return self.gap_stats.low

    def gaps(self) -> dict:
        return {"count": self.count, **self.gap_stats.to_json()}


class Conditional(ObserverLogic):
    """Each trigger (e2, frame A) must be followed by a response (e1, frame
    B) within ``within_ms``. With a pairing key a response answers only the
    trigger of the same key (an SDO request and its response); without one,
    a response answers every pending trigger."""

    def __init__(self, spec: Observer, what: str = "event") -> None:
        super().__init__(spec)
        self.within = float(spec.params["within_ms"]) / 1e3
        stale = spec.params.get("stale_ms")
        #: with no trigger for this long there is nothing to judge: unknown
        #: again (an old "ok" must not exonerate a bus or broker that went
        #: silent). Default: three trigger periods (learnt) plus the window;
        #: before a period is known, ten windows (at least 0.5 s).
        self.stale_fixed = float(stale) / 1e3 if stale else None
        self.what = what
        self.after = spec.params.get("after")
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.pending: OrderedDict[Hashable, float] = OrderedDict()
        self.answered = 0
        self.late: float | None = None  # latency of the last late answer
        self.last_answer: float | None = None
        self.last_trigger: float | None = None
        self.trigger_gap: float | None = None

    @property
    def stale(self) -> float:
        if self.stale_fixed is not None:
            return self.stale_fixed
        if self.trigger_gap is None:
            return max(10 * self.within, 0.5)
        return 3 * self.trigger_gap + self.within

    def trigger(self, now: float, key: Hashable = None) -> None:
        last = self.last_trigger
        if last is not None and now > last:
            gap = now - last
            self.trigger_gap = gap if self.trigger_gap is None else \
                self.trigger_gap + _EWMA * (gap - self.trigger_gap)
        self.last_trigger = now
        if key not in self.pending:
            self.pending[key] = now
            if len(self.pending) > MAX_PENDING:
                self.pending.popitem(last=False)
        # while ok, a trigger brings a deadline of its own (now + within)
        # and moves the staleness bound: a learned one to 3 periods and a
        # window from now, a fixed one later than the one before (which
        # ``due`` covers): nothing changes before now + within
        if self.state is OK:
            self.due = min(self.due, now + self.within)
        else:
            self.due = 0.0

    def respond(self, now: float, key: Hashable = None) -> None:
        """A response in time while ok only moves deadlines later (or ends
        them), which a ``due`` from before covers; a late one violates."""
        if key is None:
            if not self.pending:
                return
            oldest = next(iter(self.pending.values()))
            self.pending.clear()
        else:
            oldest = self.pending.pop(key, None)
            if oldest is None:
                return
            _drop_older(self.pending, oldest)
        latency = now - oldest
        self.late = latency if latency > self.within else None
        self.answered += 1
        self.last_answer = now
        if self.late is not None or self.state is not OK:
            self.due = 0.0

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        # from here on only input changes the state, but for the deadlines
        # of a pending trigger and of staleness
        self.due = INF
        if self.pending:
            first = next(iter(self.pending.values()))
            if now - first > self.within:
                return (VIOLATED, f"no {self.what} within {ms(self.within)} after {self.after}",
                        first + self.within)
            self.due = first + self.within
        if self.late is not None:
            return VIOLATED, f"{self.what} {ms(self.late)} after {self.after} (max {ms(self.within)})", \
                self.last_answer or now
        if self.last_trigger is not None:
            stale = self.stale  # (a property: learned from the triggers)
            stale_at = self.last_trigger + stale
            if now - self.last_trigger > stale:
                return UNKNOWN, f"no {self.after} for {ms(now - self.last_trigger)}", stale_at
            self.due = min(self.due, stale_at)
        if self.answered:
            return OK, f"{self.answered} answered in time", self.last_answer or now
        return UNKNOWN, f"waiting for {self.after}", now


class Calls(ObserverLogic):
    """The client calls at least every ``max_gap_ms``; with
    ``answer_within_ms`` each call is answered in time (paired by the
    correlation id)."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.max_gap = float(p["max_gap_ms"]) / 1e3
        answer = p.get("answer_within_ms")
        self.answer_within = float(answer) / 1e3 if answer else None
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.last_request: float | None = None
        self.requests = 0
        self.pending: OrderedDict[Hashable, float] = OrderedDict()
        self.late: float | None = None
        self.last_answer: float | None = None

    def request(self, now: float, corr_id: Hashable) -> None:
        self.last_request = now
        self.requests += 1
        if self.state is not OK:
            self.due = 0.0
        if self.answer_within is not None:
            if now + self.answer_within < self.due:
                self.due = now + self.answer_within
            self.pending[corr_id] = now
            if len(self.pending) > MAX_PENDING:
                self.pending.popitem(last=False)

    def response(self, now: float, corr_id: Hashable) -> None:
        sent = self.pending.pop(corr_id, None)
        if sent is None:
            return
        _drop_older(self.pending, sent)  # answered later calls: the older ones were lost
        latency = now - sent
        self.late = latency if self.answer_within is not None and latency > self.answer_within else None
        self.last_answer = now
        if self.late is not None or self.state is not OK:
            self.due = 0.0
        elif not self.pending:
            # every call answered in time, and ok: nothing changes until the
            # next call is overdue, whatever deadline ``due`` held (the
            # demo's six were evaluated at every tick for an answer's 100 ms)
            self.due = self.last_request + self.max_gap  # type: ignore[operator]

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        last = self.last_request
        self.due = INF  # violations end only with input
        if last is None:
            deadline = self.started + self.max_gap
            if now >= deadline:
                return VIOLATED, f"no call within {ms(self.max_gap)}", deadline
            self.due = deadline
            return UNKNOWN, "waiting for the first call", now
        if now - last > self.max_gap:
            return VIOLATED, f"no call for {ms(now - last)} (max {ms(self.max_gap)})", last + self.max_gap
        if self.answer_within is not None:
            if self.pending:
                first = next(iter(self.pending.values()))
                if now - first > self.answer_within:
                    return VIOLATED, f"call unanswered after {ms(now - first)}", first + self.answer_within
                self.due = first + self.answer_within
            if self.late is not None:
                return VIOLATED, f"call answered after {ms(self.late)} (max {ms(self.answer_within)})", \
                    self.last_answer or now
        self.due = min(self.due, last + self.max_gap)
        return OK, f"last call {ms(now - last)} ago", last
