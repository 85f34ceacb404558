"""Diagnosis after the fact: a recorded bus log through the model's
bus-level observers with the recorded timestamps, as fast as it goes.

The engine is pure (frames with timestamps in, a timeline out); reading the
log with python-can's LogReader is the edge. Software-level observers have
no data in a bus log: they stay unknown (they are not part of the replay's
monitor), never violated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

from .diagnosis import Kernel
from .model.types import SIGNAL_OBSERVERS, Model, ObserverState, ObserverType
from .monitor import Monitor
from .observers import build_observer
from .observers.frames import routers_for

#: observer types fed from frames
BUS_LEVEL = frozenset({ObserverType.PERIODIC_FRAME, ObserverType.CONDITIONAL_FRAME,
                       ObserverType.HEARTBEAT, ObserverType.EMCY, ObserverType.BUS_STATE,
                       ObserverType.NODE_GUARD, *SIGNAL_OBSERVERS})
TICK_S = 0.01


@dataclass
class TimelineEvent:
    t: float  # seconds from the log's start
    event: str  # violated, ok, unknown, notice, diagnosis, error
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


class ReplayEngine:
    """Feeds frames (python-can Message-like, with ``.timestamp`` and an
    optional ``.channel``) in time order; collects the timeline."""

    def __init__(self, model: Model, settle_s: float | None = None, bus: str | None = None) -> None:
        self.model = model
        logics = {oid: build_observer(spec) for oid, spec in model.observers.items()
                  if spec.type in BUS_LEVEL}
        self.monitor = Monitor(model, settle_s, logics)
        self.kernel = Kernel(model)
        routers = routers_for(model, logics)
        if bus is None:
            buses = sorted(routers)
            bus = buses[0] if buses else None
        self.router = routers[bus] if bus is not None else None
        self.horizon = max((o.window_ms for o in model.observers.values()), default=0.0) / 1e3 \
            + self.monitor.settle_s + 2 * TICK_S
        self.t0: float | None = None
        self.now = 0.0
        self.next_tick = 0.0
        self.last_frame = 0.0
        self.frames = 0
        self.timeline: list[TimelineEvent] = []
        self._diagnosed: tuple[str, ...] = ()

    def feed(self, msg: Any) -> None:
        ts = msg.timestamp
        if self.t0 is None:
            self.t0 = ts
            self.monitor.reset(0.0)
        now = ts - self.t0
        if now < self.now:  # out of order in the log: keep time monotonic
            now = self.now
        if now >= self.next_tick:
            self._advance(now)
        self.now = now
        self.last_frame = now
        self.frames += 1
        if self.router is not None:
            self.router.route(now, msg)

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

    def _tick(self, now: float) -> None:
        changes = self.monitor.tick(now)
        for change in changes:
            self.timeline.append(TimelineEvent(change.at, change.state.value, change.observer,
                                               detail=change.detail))
        for notice in self.monitor.notices():
            self.timeline.append(TimelineEvent(notice.at, "notice", notice.observer, detail=notice.what))
        if self.monitor.stable(now):
            violated = tuple(self.monitor.violated())
            if violated != self._diagnosed:
                self._diagnose(self.monitor.last_change + self.monitor.settle_s, violated)

    def _diagnose(self, at: float, violated: tuple[str, ...]) -> None:
        self._diagnosed = violated
        states = {oid: logic.state for oid, logic in self.monitor.logics.items()
                  if logic.state is not ObserverState.UNKNOWN}
        result = self.kernel.diagnose(states)
        top = result.first().components if result.conflicts else ()
        extra: dict[str, Any] = {"violated": list(violated), "count": result.count}
        if result.unexplained:
            extra["unexplained"] = list(result.unexplained)
        detail = "all services work properly" if not result.fault else \
            f"{result.count} minimal diagnos{'is' if result.count == 1 else 'es'}"
        self.timeline.append(TimelineEvent(at, "diagnosis", components=top, detail=detail, extra=extra))

    def finish(self, end: float | None = None) -> list[TimelineEvent]:
        """Tick up to the end of the log (the last frame: the recording
        stopped there, not the bus) or to ``end``, diagnose what is still
        unsettled, and return the timeline in time order."""
        if self.t0 is None:
            return []
        end = self.last_frame if end is None else end
        self._advance(end)
        violated = tuple(self.monitor.violated())
        if violated != self._diagnosed:  # the log ended before the settle time passed
            self._diagnose(end, violated)
            self.timeline[-1].extra["settled"] = False
        return sorted(self.timeline, key=lambda e: e.t)


class LogError(Exception):
    pass


def read_log(path: str) -> Iterator[Any]:
    """Messages of a recorded log (any format python-can's LogReader reads);
    a broken log raises LogError after what could be read."""
    import can

    try:
        reader = can.LogReader(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a broken log
        raise LogError(f"{path}: cannot read: {exc}") from exc
    n = 0
    try:
        with reader:
            for msg in reader:
                n += 1
                yield msg
    except Exception as exc:  # noqa: BLE001 - readers raise many kinds on corrupt input
        raise LogError(f"{path}: broken after message {n}: {type(exc).__name__}: {exc}") from exc


def replay(model: Model, messages: Iterable[Any], settle_s: float | None = None,
           bus: str | None = None) -> tuple[list[TimelineEvent], ReplayEngine, str | None]:
    engine = ReplayEngine(model, settle_s, bus)
    error = None
    try:
        for msg in messages:
            engine.feed(msg)
    except LogError as exc:
        error = str(exc)
    timeline = engine.finish()
    if error is not None:
        timeline.append(TimelineEvent(engine.now, "error", detail=error))
    return timeline, engine, error
