"""The monitor (pure): owns the observers, tracks their state changes, and
hands a stable snapshot to the diagnosis once no state has changed for the
settle time (the paper, section 4)."""

from __future__ import annotations

from typing import Iterable

from .model.types import Model, ObserverState
from .observers import Notice, ObserverLogic, Transition, build_observers


class Monitor:
    def __init__(self, model: Model, settle_s: float | None = None,
                 logics: dict[str, ObserverLogic] | None = None) -> None:
        self.model = model
        self.settle_s = settle_s if settle_s is not None else model.derived_settle_ms() / 1e3
        self.logics = logics if logics is not None else build_observers(model)
        self.last_change = 0.0
        self.suspended = False

    def reset(self, now: float, observers: Iterable[str] | None = None) -> None:
        """Observers back to ``unknown`` (all, or the named ones)."""
        for oid in (observers if observers is not None else self.logics):
            self.logics[oid].reset(now)
        self.last_change = now

    def tick(self, now: float) -> list[Transition]:
        changes = []
        for logic in self.logics.values():
            change = logic.tick(now)
            if change is not None:
                changes.append(change)
        if changes:
            self.last_change = max(max(c.at for c in changes), self.last_change)
        return changes

    def notices(self) -> list[Notice]:
        out: list[Notice] = []
        for logic in self.logics.values():
            if logic.notices:
                out.extend(logic.take_notices())
        return sorted(out, key=lambda n: n.at)

    def states(self) -> dict[str, ObserverState]:
        return {oid: logic.state for oid, logic in self.logics.items()}

    def violated(self) -> list[str]:
        return sorted(oid for oid, l in self.logics.items() if l.state is ObserverState.VIOLATED)

    def stable(self, now: float) -> bool:
        """No observer changed state for the settle time."""
        return now - self.last_change >= self.settle_s

    def all_ok(self) -> bool:
        return all(l.state is ObserverState.OK for l in self.logics.values())
