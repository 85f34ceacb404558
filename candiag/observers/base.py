"""Observers as small state machines (DESIGN.md): fed with events and with
the time, each reports ``ok``, ``violated`` or ``unknown``. No observer reads
the clock or sleeps: ``now`` (seconds of a monotonic clock) is an argument of
every call.

Feeding methods only record; :meth:`ObserverLogic.tick` evaluates. A state
change carries the time it really happened (a deadline that passed between
two ticks is reported at the deadline, not at the tick).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..model.types import Observer, ObserverState

OK, VIOLATED, UNKNOWN = ObserverState.OK, ObserverState.VIOLATED, ObserverState.UNKNOWN


@dataclass(frozen=True)
class Transition:
    """An observer changed state at ``at`` (seconds, monotonic)."""

    observer: str
    state: ObserverState
    at: float
    detail: str


@dataclass(frozen=True)
class Notice:
    """Something worth reporting that is not a state change (an unexpected
    boot-up, a decoded EMCY)."""

    observer: str
    at: float
    what: str


class ObserverLogic:
    """Base of every observer's logic."""

    def __init__(self, spec: Observer) -> None:
        self.spec = spec
        self.id = spec.id
        self.state = UNKNOWN
        self.since = 0.0
        self.detail = "not started"
        self.started = 0.0
        self.notices: list[Notice] = []

    def reset(self, now: float) -> None:
        """Back to ``unknown``, watching afresh from ``now``."""
        self.started = now
        self.state = UNKNOWN
        self.since = now
        self.detail = "started"
        self._reset(now)

    def _reset(self, now: float) -> None:
        """Subclasses forget what they saw."""

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        """(state, detail, since when) at ``now``."""
        raise NotImplementedError

    def tick(self, now: float) -> Transition | None:
        state, detail, at = self.evaluate(now)
        if state is self.state:
            self.detail = detail
            return None
        self.state, self.detail = state, detail
        self.since = min(max(at, self.since), now)
        return Transition(self.id, state, self.since, detail)

    def take_notices(self) -> list[Notice]:
        notices, self.notices = self.notices, []
        return notices

    def status(self, now: float) -> dict:
        """What the health report shows of this observer."""
        return {"id": self.id, "type": self.spec.type.value, "state": self.state.value,
                "since_s": round(now - self.since, 3), "detail": self.detail}


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.0f} ms"
