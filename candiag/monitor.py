"""The monitor (pure): owns the observers, tracks their state changes, and
hands a stable snapshot to the diagnosis once no state has changed for the
settle time (the paper, section 4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

from .model.types import Model, ObserverState
from .observers import Notice, ObserverLogic, Transition, build_observers

#: how far behind ``now`` a source's horizon may hold its observers: the
#: agent's frame readers sleep 200 ms between batches (Agent
#: frame_coalesce_s), and a batch may come 100 ms late before a frame that
#: waits in the socket could look missing (0.2 s with batches 100 ms apart)
MAX_LAG_S = 0.3
#: a clock gap (of the agent's loop, of a reader's horizon) beyond this is a
#: stall: the time was not looked at, so what happened in it is unknown
STALL_S = 0.5


@dataclass(frozen=True)
class Stall:
    """``source`` (``agent``: the loop itself; else a reader) did not look
    from ``since`` to ``until``: the observers it feeds were re-armed at
    ``until`` and nothing from that time counts as evidence."""

    source: str
    since: float
    until: float


class _Source:
    """The observers fed by one batching reader, and how far it lags."""

    __slots__ = ("horizon", "logics", "ids", "name", "armed", "behind", "judged")

    def __init__(self, horizon: Callable[[], float], logics: list[ObserverLogic], name: str) -> None:
        self.horizon, self.logics, self.name = horizon, logics, name
        self.ids = [logic.id for logic in logics]
        self.armed = 0.0  # its observers' last reset
        self.behind: float | None = None  # where it fell more than STALL_S behind
        #: where its observers were evaluated at the last tick (or reset)
        self.judged = -float("inf")


class Monitor:
    def __init__(self, model: Model, settle_s: float | None = None,
                 logics: dict[str, ObserverLogic] | None = None) -> None:
        self.model = model
        self.settle_s = settle_s if settle_s is not None else model.derived_settle_ms() / 1e3
        self.logics = logics if logics is not None else build_observers(model)
        self.last_change = 0.0
        #: an observer that went unknown to decide will have decided by then
        self.deciding_until = 0.0
        self.suspended = False
        self._at_now: list[ObserverLogic] = list(self.logics.values())
        self._noisy = [l for l in self.logics.values() if l.makes_notices]
        self._violated = {oid for oid, l in self.logics.items() if l.state is ObserverState.VIOLATED}
        self._by_horizon: list[_Source] = []
        #: a reader that falls more than this behind ``now`` and catches up
        #: again stalled (None: never)
        self.stall_s: float | None = STALL_S
        self._stalls: list[Stall] = []

    def reset(self, now: float, observers: Iterable[str] | None = None) -> None:
        """Observers back to ``unknown`` (all, or the named ones)."""
        for oid in (observers if observers is not None else self.logics):
            self.logics[oid].reset(now)
        if observers is None:
            for source in self._by_horizon:
                source.armed, source.behind, source.judged = now, None, now
        self._violated = {oid for oid, l in self.logics.items() if l.state is ObserverState.VIOLATED}
        self.last_change = now

    def set_horizons(self, sources: Iterable[tuple[Callable[[], float], Iterable[str]]],
                     names: Sequence[str] | None = None) -> None:
        """Observers fed by a source that reads in batches are evaluated at
        that source's horizon (the time up to which it has delivered all
        it received), never later than ``now`` and never more than
        :data:`MAX_LAG_S` before it: a frame that reached the socket but
        is not routed yet must not look missing, and a reader that hangs
        must not hold its observers still. A reader that was more than
        ``stall_s`` behind and catches up stalled (``names``: the readers'
        names in its :class:`Stall`)."""
        grouped: set[str] = set()
        self._by_horizon = []
        for i, (horizon, oids) in enumerate(sources):
            group = [self.logics[oid] for oid in oids if oid in self.logics]
            grouped.update(l.id for l in group)
            if group:
                self._by_horizon.append(
                    _Source(horizon, group, names[i] if names is not None else f"source {i}"))
        self._at_now = [l for oid, l in self.logics.items() if oid not in grouped]

    def tick(self, now: float) -> list[Transition]:
        changes = []
        groups = [(now, self._at_now)]
        for source in self._by_horizon:
            source.judged = at = self._source_at(source, now)
            groups.append((at, source.logics))
        for at, logics in groups:
            for logic in logics:
                if at >= logic.due:  # the check of ObserverLogic.tick, without the call
                    change = logic.tick(at)
                    if change is not None:
                        changes.append(change)
        if changes:
            self.last_change = max(max(c.at for c in changes), self.last_change)
            for c in changes:
                if c.state is ObserverState.VIOLATED:
                    self._violated.add(c.observer)
                else:
                    self._violated.discard(c.observer)
                    if c.state is ObserverState.UNKNOWN:
                        self.deciding_until = max(self.deciding_until, self.logics[c.observer].deciding_until)
        return changes

    def _source_at(self, source: _Source, now: float) -> float:
        """Where a reader's observers are evaluated now; a reader that was
        more than ``stall_s`` behind and has caught up (to MAX_LAG_S) did
        not look meanwhile: its observers are re-armed and the stall kept
        for :meth:`stalls`."""
        raw = source.horizon()
        if self.stall_s is not None:
            seen = max(raw, source.armed)
            if source.behind is None:
                if now - seen > self.stall_s:
                    source.behind = seen
            elif now - seen <= MAX_LAG_S:
                self._stalls.append(Stall(source.name, source.behind, now))
                self.reset(now, source.ids)
                source.armed, source.behind = now, None
        return _held(raw, now)

    def stalls(self) -> list[Stall]:
        """The readers' stalls found since the last call."""
        out, self._stalls = self._stalls, []
        return out

    def horizon(self, now: float) -> float:
        """The time up to which every observer has had all its input."""
        return min([now] + [_held(s.horizon(), now) for s in self._by_horizon])

    def judged(self, now: float) -> float:
        """The time up to which every observer has had all its input and
        been judged on it: :meth:`horizon`, but for each reader no later
        than where the last :meth:`tick` evaluated its observers. A reader
        delivers between a tick and the look at its result: its horizon
        then says more than its observers were asked (one deciding until
        just after the tick's horizon has not decided yet)."""
        return min([now] + [min(s.judged, _held(s.horizon(), now)) for s in self._by_horizon])

    def notices(self) -> list[Notice]:
        out: list[Notice] = []
        for logic in self._noisy:
            if logic.notices:
                out.extend(logic.take_notices())
        return sorted(out, key=lambda n: n.at)

    def states(self) -> dict[str, ObserverState]:
        return {oid: logic.state for oid, logic in self.logics.items()}

    def violated(self) -> list[str]:
        """Violated observers (as of the last tick or reset), sorted."""
        return sorted(self._violated) if self._violated else []

    def stable(self, now: float) -> bool:
        """No observer changed state for the settle time, as far as every
        source has delivered its input and its observers were judged on it
        (:meth:`judged`), and none is deciding
        (:attr:`ObserverLogic.deciding_until`)."""
        return self._settled_at(self.judged(now))

    def delivered(self, now: float) -> bool:
        """:meth:`stable` once the next tick at ``now`` has judged what the
        readers have delivered so far (:meth:`horizon`): what the agent
        waits for after waking its readers, before that tick."""
        return self._settled_at(self.horizon(now))

    def settled_by_clock(self, now: float) -> bool:
        """The settle time is over by the clock, whatever the horizons."""
        return self._settled_at(now)

    def _settled_at(self, t: float) -> bool:
        """As of ``t``: no change for the settle time, and none deciding."""
        return t - self.last_change >= self.settle_s and t >= self.deciding_until

    def all_ok(self) -> bool:
        return all(l.state is ObserverState.OK for l in self.logics.values())


def _held(horizon: float, now: float) -> float:
    """Where a source's observers are evaluated: its horizon, within
    MAX_LAG_S before ``now`` and never after it."""
    return min(now, max(horizon, now - MAX_LAG_S))
