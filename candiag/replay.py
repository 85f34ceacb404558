"""Diagnosis after the fact: a recorded bus log through the model's
bus-level observers with the recorded timestamps, as fast as it goes.

The engine is pure (frames with timestamps in, a timeline out); reading the
log (:mod:`candiag.buslog`) is the edge. Software-level observers have
no data in a bus log: they stay unknown (they are not part of the replay's
monitor), never violated.

Timestamps are taken as they are while they go forward by at most
:data:`JUMP_S` a frame. Otherwise:

- a timestamp that is no time (NaN, infinite, :data:`MAX_TIMESTAMP` or
  more from 0) is reported, and its frame judged where it arrived (at the
  time of the frame before);
- a step back is reported and its frame judged where it arrived; when the
  next frame goes on from the earlier time, the log's clock was reset and
  the replay follows it from there;
- a step forward by more than :data:`JUMP_S` waits for the next frame: if
  that one is back near the earlier time, the step was a spike, reported
  and judged where it arrived; else the log really was silent so long.

No gap is measured across any of these (:meth:`Periodic.resync`): a jump
back never makes "gaps of 0 ms".
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from .buslog import BusLog, LogError
from .diagnosis import Kernel
from .repair import plan_repair
from .model.types import SIGNAL_OBSERVERS, Model, ObserverState, ObserverType
from .monitor import Monitor
from .observers import ForeignFrames, Periodic, build_observer
from .observers.frames import routers_for
from .report import build_report

__all__ = ["BusLog", "LogError", "ReplayEngine", "TimelineEvent", "read_log", "replay"]

#: observer types fed from frames
BUS_LEVEL = frozenset({ObserverType.PERIODIC_FRAME, ObserverType.CONDITIONAL_FRAME,
                       ObserverType.HEARTBEAT, ObserverType.EMCY, ObserverType.BUS_STATE,
                       ObserverType.NODE_GUARD, ObserverType.FOREIGN_FRAMES, *SIGNAL_OBSERVERS})
TICK_S = 0.01
#: a forward step over this between two frames is checked against the next frame
JUMP_S = 0.05
#: a timestamp this far from 0 is no time (1e10 s after 1970 is the year 2286)
MAX_TIMESTAMP = 1e10
#: a recorded end this much before the last frame is still the end (BLF's
#: header keeps milliseconds)
END_SLACK_S = 0.001
#: with a sink, events are handed on once the replay is this far past them
#: (an event is never dated before the tick that came before it; the rest
#: is margin): the timeline is not kept, memory stays flat in the log's length
FLUSH_LAG_S = 1.0
#: timestamp problems kept with their place (all are counted)
MAX_REPORTED = 5


@dataclass
class TimelineEvent:
    t: float  # seconds from the log's start
    event: str  # violated, ok, unknown, notice, diagnosis, error, summary
    observer: str | None = None
    components: tuple[str, ...] | None = None
    detail: str = ""
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        out: dict[str, Any] = {"t": round(self.t, 6), "event": self.event}
        if self.observer is not None:
            out["observer"] = self.observer
        if self.components is not None:
            out["components"] = list(self.components)
        if self.detail:
            out["detail"] = self.detail
        out.update(self.extra)
        return out


class TimestampIssues:
    """Counts of the timestamps not taken as they are, and the first few."""

    KINDS = ("not_a_time", "back", "ahead")

    def __init__(self) -> None:
        self.counts = dict.fromkeys(self.KINDS, 0)
        self.first: list[dict] = []

    def add(self, kind: str, where: dict, detail: str) -> None:
        self.counts[kind] += 1
        if len(self.first) < MAX_REPORTED:
            self.first.append({**where, "kind": kind, "detail": detail})

    def __bool__(self) -> bool:
        return any(self.counts.values())

    def to_json(self) -> dict:
        return {**self.counts, "first": self.first}


class ReplayEngine:
    """Feeds frames (python-can Message-like, with ``.timestamp``, and a
    ``.line`` where the reader knows it) in the log's order; collects the
    timeline, or with ``sink`` hands each event to it in time order as soon
    as no earlier one can come."""

    def __init__(self, model: Model, settle_s: float | None = None, bus: str | None = None,
                 sink: Callable[[TimelineEvent], None] | None = None) -> None:
        self.model = model
        logics = {oid: build_observer(spec) for oid, spec in model.observers.items()
                  if spec.type in BUS_LEVEL}
        self.monitor = Monitor(model, settle_s, logics)
        self.kernel = Kernel(model)
        routers = routers_for(model, logics)
        if bus is None:
            buses = sorted(routers)
            bus = buses[0] if buses else None
        self.bus = bus
        self.router = routers[bus] if bus is not None else None
        self._periodic = [logic for logic in logics.values() if isinstance(logic, (Periodic, ForeignFrames))]
        self.horizon = max((o.window_ms for o in model.observers.values()), default=0.0) / 1e3 \
            + self.monitor.settle_s + 2 * TICK_S
        #: the log's time minus this is ``now`` (None before the first frame with a time)
        self.base: float | None = None
        self.now = 0.0
        self.next_tick = 0.0
        self.last_frame = 0.0
        self.frames = 0
        self.judged_to: float | None = None  # set by finish()
        self.end_from: str | None = None
        self.timestamps = TimestampIssues()
        self.timeline: list[TimelineEvent] = []
        self.faults = 0  # diagnoses with something violated
        self._sink = sink
        self._pending: list[tuple[float, int, TimelineEvent]] = []  # a heap, with a sink
        self._emitted = 0
        self._last_tick = 0.0
        self._diagnosed: tuple[str, ...] = ()
        self._held: tuple[Any, float] | None = None  # a frame after a forward jump
        self._back: tuple[float, int] | None = None  # (time, frame number) of the last step back
        self.monitor.reset(0.0)

    @property
    def t0(self) -> float | None:
        """The log's time at t = 0 (its first frame's; moved by a clock reset; None
        before a frame with a time)."""
        return self.base

    def feed(self, msg: Any) -> None:
        base = self.base
        if base is not None and self._held is None:
            try:
                now = msg.timestamp - base
            except TypeError:  # no number at all: the slow path says so
                now = math.nan
            last = self.now
            if last <= now <= last + JUMP_S:  # false for NaN too
                self._route(now, msg)
                return
        self._irregular(msg)

    def _route(self, now: float, msg: Any) -> None:
        if now >= self.next_tick:
            self._advance(now)
        self.now = self.last_frame = now
        self.frames += 1
        if self.router is not None:
            self.router.route(now, msg)

    def _where(self, msg: Any) -> dict:
        line = getattr(msg, "line", None)
        return {"line": line} if isinstance(line, int) else {"frame": self.frames + 1}

    def _at_arrival(self, msg: Any) -> None:
        """Judge ``msg`` at the time of the frame before, measuring no gap."""
        for logic in self._periodic:
            logic.resync()
        self._route(self.now, msg)

    def _irregular(self, msg: Any) -> None:
        """The slow path: the first frame, a held one, a step back or
        forward, a timestamp that is no time (see the module's docstring)."""
        ts = msg.timestamp
        if not isinstance(ts, (int, float)) or not math.isfinite(ts) or abs(ts) >= MAX_TIMESTAMP:
            self._release()
            self.timestamps.add("not_a_time", self._where(msg), f"timestamp {ts!r}")
            self._at_arrival(msg)
            return
        if self.base is None:
            self.base = ts - self.now  # frames before without a time were at 0
            self._route(self.now, msg)
            return
        now = ts - self.base
        held = self._held
        if held is not None:
            self._held = None
            held_msg, held_now = held
            if now >= held_now - JUMP_S:  # the silence before it was real
                self._route(held_now, held_msg)
            else:
                self.timestamps.add("ahead", self._where(held_msg),
                                    f"{held_now - self.now:.6g} s ahead of the frames around it")
                self._at_arrival(held_msg)
        last = self.now
        if now < last:
            back = self._back
            if back is not None and back[1] == self.frames and ts >= back[0]:
                # the frame before stepped back and this one goes on from it:
                # the log's clock was reset; follow it from here
                self.base = back[0] - last
                now = ts - self.base
            else:
                self.timestamps.add("back", self._where(msg), f"{last - now:.6g} s back")
                self._back = (ts, self.frames + 1)
                self._at_arrival(msg)
                return
        if now > last + JUMP_S:
            self._held = (msg, now)
            return
        self._route(now, msg)

    def _release(self) -> None:
        """A held frame is taken as it is (nothing after it tells otherwise)."""
        if self._held is not None:
            msg, now = self._held
            self._held = None
            self._route(now, msg)

    def _advance(self, now: float) -> None:
        """Tick up to ``now``: every TICK_S while anything can still change
        after the last frame, then straight to ``now``."""
        t = self.next_tick
        stop_fine = min(now, self.last_frame + self.horizon)
        while t < stop_fine:
            self._tick(t)
            t += TICK_S
        self._tick(now)
        self.next_tick = now + TICK_S

    def _emit(self, event: TimelineEvent) -> TimelineEvent:
        if self._sink is None:
            self.timeline.append(event)
        else:
            heapq.heappush(self._pending, (event.t, self._emitted, event))
        self._emitted += 1
        return event

    def _flush(self, before: float) -> None:
        pending, sink = self._pending, self._sink
        while pending and pending[0][0] < before:
            sink(heapq.heappop(pending)[2])  # type: ignore[misc]

    def _tick(self, now: float) -> None:
        if self._pending:
            self._flush(self._last_tick - FLUSH_LAG_S)
        self._last_tick = now
        changes = self.monitor.tick(now)
        for change in changes:
            self._emit(TimelineEvent(change.at, change.state.value, change.observer, detail=change.detail))
        for notice in self.monitor.notices():
            self._emit(TimelineEvent(notice.at, "notice", notice.observer, detail=notice.what))
        if self.monitor.stable(now):
            violated = tuple(self.monitor.violated())
            if violated != self._diagnosed:
                self._diagnose(self.monitor.last_change + self.monitor.settle_s, violated)

    def _diagnose(self, at: float, violated: tuple[str, ...]) -> TimelineEvent:
        self._diagnosed = violated
        states = {oid: logic.state for oid, logic in self.monitor.logics.items()
                  if logic.state is not ObserverState.UNKNOWN}
        result = self.kernel.diagnose(states)
        first = result.first()
        top = first.components if result.conflicts else ()
        extra: dict[str, Any] = {"violated": list(violated), "count": result.count}
        if top:  # what the agent would do: restart, reinitialise (its SDO list), or report
            modes = dict(zip(first.components, first.modes))
            extra["modes"] = modes
            extra["repair"] = plan_repair(self.model, top, modes).describe()
        if result.unexplained:
            extra["unexplained"] = list(result.unexplained)
        detail = "all services work properly" if not result.fault else \
            f"{result.count} minimal diagnos{'is' if result.count == 1 else 'es'}"
        if violated:
            self.faults += 1
        return self._emit(TimelineEvent(at, "diagnosis", components=top, detail=detail, extra=extra))

    def finish(self, end: float | None = None, end_from: str | None = None) -> list[TimelineEvent]:
        """Tick up to the end of the recording, ``end`` (seconds on the
        timeline's clock, from ``end_from``) where it is known, else the
        last frame, diagnose what is still unsettled, and return the
        timeline in time order (with a sink: hand the rest to it, return
        nothing)."""
        self._release()
        if self.base is None and not self.frames:
            self.judged_to = 0.0
            return []
        judged_to = self.last_frame
        if end is not None and math.isfinite(end) and end >= judged_to - END_SLACK_S:
            judged_to, self.end_from = max(end, judged_to), end_from
        self.judged_to = judged_to
        self._advance(judged_to)
        violated = tuple(self.monitor.violated())
        if violated != self._diagnosed:  # the log ended before the settle time passed
            self._diagnose(judged_to, violated).extra["settled"] = False
        if self._sink is not None:
            self._flush(math.inf)
            return []
        return sorted(self.timeline, key=lambda e: e.t)

    def waiting(self) -> list[str]:
        """Observers still waiting at the end: for their first input
        (unknown), or for input due after it (a heartbeat, a periodic
        frame, an answer), which the silence after the end would decide."""
        end = self.judged_to if self.judged_to is not None else self.last_frame
        return sorted(oid for oid, logic in self.monitor.logics.items()
                      if logic.state is ObserverState.UNKNOWN or end < logic.due < math.inf)

    def summary(self) -> dict:
        """What the replay judged: up to when and on what grounds, the
        observers still waiting, the timestamps not taken as they are, and
        the replayed bus as the health report gives it (per id gap
        statistics)."""
        judged_to = self.judged_to if self.judged_to is not None else self.last_frame
        out: dict[str, Any] = {
            "frames": self.frames, "last_frame_s": round(self.last_frame, 6),
            "judged_to_s": round(judged_to, 6), "end_from": self.end_from,
            "waiting": self.waiting(), "timestamps": self.timestamps.to_json(),
        }
        if self.router is not None:
            routers = {self.bus: self.router}
            report = build_report(self.model, self.monitor.logics, judged_to, routers=routers, started=0.0)
            out["bus"] = next(b for b in report["buses"] if b["id"] == self.bus)
        return out


def read_log(path: str, fmt: str | None = None) -> BusLog:
    """A recorded log (any format python-can reads; ``-``: standard input,
    candump's format unless ``fmt``) to iterate once; LogError at once
    where it cannot be opened."""
    return BusLog(path, fmt)


def replay(model: Model, messages: Iterable[Any], settle_s: float | None = None,
           bus: str | None = None, end: float | None = None,
           sink: Callable[[TimelineEvent], None] | None = None,
           ) -> tuple[list[TimelineEvent], ReplayEngine, str | None]:
    """The timeline of ``messages`` (a :class:`BusLog`, or any frames),
    the engine (its :meth:`~ReplayEngine.summary`), and the error that
    stopped the reading (None if it read to the end). ``end``: seconds on
    the timeline's clock up to which the recording went on (else the
    log's own end where its format records it, else its last frame).
    With ``sink`` the events go to it as they are found (the error last)
    and the timeline returned is empty."""
    engine = ReplayEngine(model, settle_s, bus, sink)
    error = None
    feed = engine.feed
    try:
        for msg in messages:
            feed(msg)
    except LogError as exc:
        error = str(exc)
    error = error or getattr(messages, "error", None)
    end_from = "--end" if end is not None else None
    log_end = getattr(messages, "end", None)
    if end is None and log_end is not None:
        engine._release()
        if engine.base is not None:
            end, end_from = log_end - engine.base, getattr(messages, "end_from", None)
    timeline = engine.finish(end, end_from)
    if error is not None:
        event = TimelineEvent(engine.now, "error", detail=error)
        if sink is None:
            timeline.append(event)
        else:
            sink(event)
    return timeline, engine, error
