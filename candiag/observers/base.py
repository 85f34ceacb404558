"""Observers as small state machines (DESIGN.md): fed with events and with
the time, each reports ``ok``, ``violated`` or ``unknown``. No observer reads
the clock or sleeps: ``now`` (seconds of a monotonic clock) is an argument of
every call.

Feeding methods only record; :meth:`ObserverLogic.tick` evaluates. A state
change carries the time it really happened (a deadline that passed between
two ticks is reported at the deadline, not at the tick).

Ticks are cheap where nothing can change: an evaluation leaves in ``due``
the earliest time at which the state could change without new input (the
next deadline; ``inf`` where only input can change it; 0 where it must be
looked at on every tick), and a tick before ``due`` returns at once. A feed
that may change the state on its own account (the first event, a wrong
DLC, a late answer, an EMCY) or bring a deadline forward sets ``due`` back;
an ordinary feed in time only moves deadlines later, which a ``due`` from
before still covers (the observer is evaluated early, finds nothing, and
sets the later ``due``). Where an ok observer's feed leaves one deadline
as the only thing that can change it (every call answered, a heartbeat in
state, CPU progress), the feed sets ``due`` to it itself: fed in time, it
is not evaluated at all. ``tests/test_observer_due.py`` checks that this
gives exactly the transitions of evaluating on every tick, at the same
ticks. The ``detail`` shown between transitions is refreshed by
:meth:`ObserverLogic.status`.
"""

from __future__ import annotations

from dataclasses import dataclass

INF = float("inf")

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

    #: whether it ever appends to ``notices`` (the monitor collects only those)
    makes_notices = False
    #: set by an observer whose change to ``unknown`` means it is deciding:
    #: until this time no snapshot is stable (Monitor.stable), so that no
    #: diagnosis is made without the verdict it is about to give
    deciding_until = -INF

    def __init__(self, spec: Observer) -> None:
        self.spec = spec
        self.id = spec.id
        self.state = UNKNOWN
        self.since = 0.0
        self.detail = "not started"
        self.started = 0.0
        self.notices: list[Notice] = []
        #: no tick evaluates before this time (see the module's docstring)
        self.due = 0.0

    def reset(self, now: float) -> None:
        """Back to ``unknown``, watching afresh from ``now``."""
        self.started = now
        self.state = UNKNOWN
        self.since = now
        self.detail = "started"
        # nothing to judge before it started: a source's horizon may still be
        # earlier (frames read in a batch), and a transition must not predate it
        self.due = now
        self._reset(now)

    def _reset(self, now: float) -> None:
        """Subclasses forget what they saw."""

    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        """(state, detail, since when) at ``now``."""
        raise NotImplementedError

    def tick(self, now: float) -> Transition | None:
        if now < self.due or now < self.started:  # (a feed may have set due back)
            return None
        self.due = 0.0  # evaluate() sets the next one where it knows it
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

    def current_detail(self, now: float) -> str:
        """The detail at ``now`` (ticks skipped while nothing could change
        leave ``detail`` as it was at the last evaluation)."""
        due = self.due
        state, detail, _ = self.evaluate(now)
        self.due = due  # a look, not a tick: the next tick still evaluates when due
        return detail if state is self.state else self.detail

    def status(self, now: float) -> dict:
        """What the health report shows of this observer."""
        return {"id": self.id, "type": self.spec.type.value, "state": self.state.value,
                "since_s": round(now - self.since, 3), "detail": self.current_detail(now)}


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.0f} ms"
