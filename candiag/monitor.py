"""The monitor (pure): owns the observers, tracks their state changes, and
hands a stable snapshot to the diagnosis once no state has changed for the
settle time (the paper, section 4)."""

from __future__ import annotations

from typing import Callable, Iterable

from .model.types import Model, ObserverState
from .observers import Notice, ObserverLogic, Transition, build_observers

#: how far behind ``now`` a source's horizon may hold its observers
MAX_LAG_S = 0.2


class Monitor:
    def __init__(self, model: Model, settle_s: float | None = None,
                 logics: dict[str, ObserverLogic] | None = None) -> None:
        self.model = model
        self.settle_s = settle_s if settle_s is not None else model.derived_settle_ms() / 1e3
        self.logics = logics if logics is not None else build_observers(model)
        self.last_change = 0.0
        self.suspended = False
        self._at_now: list[ObserverLogic] = list(self.logics.values())
        self._noisy = [l for l in self.logics.values() if l.makes_notices]
        self._violated = {oid for oid, l in self.logics.items() if l.state is ObserverState.VIOLATED}
        self._by_horizon: list[tuple[Callable[[], float], list[ObserverLogic]]] = []

    def reset(self, now: float, observers: Iterable[str] | None = None) -> None:
        """Observers back to ``unknown`` (all, or the named ones)."""
        for oid in (observers if observers is not None else self.logics):
            self.logics[oid].reset(now)
        self._violated = {oid for oid, l in self.logics.items() if l.state is ObserverState.VIOLATED}
        self.last_change = now

    def set_horizons(self, sources: Iterable[tuple[Callable[[], float], Iterable[str]]]) -> None:
        """Observers fed by a source that reads in batches are evaluated at
        that source's horizon (the time up to which it has delivered all
        it received), never later than ``now`` and never more than
        :data:`MAX_LAG_S` before it: a frame that reached the socket but
        is not routed yet must not look missing, and a reader that hangs
        must not hold its observers still."""
        grouped: set[str] = set()
        self._by_horizon = []
        for horizon, oids in sources:
            group = [self.logics[oid] for oid in oids if oid in self.logics]
            grouped.update(l.id for l in group)
            if group:
                self._by_horizon.append((horizon, group))
        self._at_now = [l for oid, l in self.logics.items() if oid not in grouped]

    def tick(self, now: float) -> list[Transition]:
        changes = []
        groups = [(now, self._at_now)] + [(_held(h, now), g) for h, g in self._by_horizon]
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
        return changes

    def horizon(self, now: float) -> float:
        """The time up to which every observer has had all its input."""
        return min([now] + [_held(h, now) for h, _ in self._by_horizon])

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
        source has delivered its input (:meth:`horizon`)."""
        return self.horizon(now) - self.last_change >= self.settle_s

    def settled_by_clock(self, now: float) -> bool:
        """The settle time is over by the clock, whatever the horizons."""
        return now - self.last_change >= self.settle_s

    def all_ok(self) -> bool:
        return all(l.state is ObserverState.OK for l in self.logics.values())


def _held(horizon: Callable[[], float], now: float) -> float:
    """Where a source's observers are evaluated: its horizon, within
    MAX_LAG_S before ``now`` and never after it."""
    return min(now, max(horizon(), now - MAX_LAG_S))
