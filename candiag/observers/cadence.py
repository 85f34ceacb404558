"""Frames beside a producer's own cadence: evidence of a transmitter the
model does not name (pure).

A periodic frame's producer sends on a cadence: one frame a period, each
within a small jitter of a slot that moves on by the period. A babbling
producer breaks that cadence (its timer runs fast or wild). Another
transmitter on the same id (a foreign node, a tool left on the bus) leaves
it intact and adds frames between, or beside, the producer's slots. So
extra frames while every slot is still met are evidence against the bus's
foreign transmitter, not against the producer (issue 11): the loader gives
every ``periodic_frame`` observer with a ``min_gap_ms`` (a rate bound) a
twin of this type on the bus's foreign transmitter (``OBSERVER.foreign``).

How it reads the frames:

- **Learning**: the first :data:`LEARN_GAPS` gaps give the period (their
  median) and the jitter, if they are alike (within :data:`LEARN_SPREAD`
  of the median) and within the observer's bounds; else it learns on.
  After :data:`LEARN_GIVE_UP` gaps without a cadence the stream is
  irregular (an event-driven frame): nothing beside a cadence can be told,
  and the observer is ``ok`` with a detail that says so.
- **Slots**: a frame within the tolerance of the current slot meets it (the
  first one; the slot follows it a little, :data:`PHASE_GAIN`, and the
  period follows the producer's clock, :data:`PERIOD_GAIN`); a second frame
  in the same slot, or one between slots, is an *extra*; a slot that ends
  without a frame is a *miss*. The tolerance is four times the jitter seen
  at the slots plus half a millisecond, at least 1 ms and at most a quarter
  of the period.
- **Judging**, over the last :data:`WINDOW_SLOTS` periods: a late frame
  makes a miss and an extra, so the evidence is the extras beyond the
  misses. *Violated* with :data:`MIN_EXTRAS` of them and at most
  :data:`MAX_MISSES` misses (the cadence intact); *unknown* where the
  cadence is broken too (misses beside the extras: the producer's own
  babbling cannot be told from another's frames), or where the extras are
  denser than :data:`MAX_EXTRAS_PER_SLOT` a slot (a babbling idiot: any
  cadence can be picked out of them); *ok* otherwise.
- A silence of more than the window ends the cadence (that is the periodic
  observer's fault to see); the next frames lock on again.

What it cannot tell: a producer that sends twice a period, on time, reads
as another transmitter beside it. It is then reported, not repaired: the
diagnosis names a component that is never restarted.
"""

from __future__ import annotations

from collections import deque

from ..model.types import Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, ObserverLogic, ms

#: gaps that the period is learned from
LEARN_GAPS = 8
#: a gap of a cadence is within this fraction of the median gap
LEARN_SPREAD = 0.25
#: gaps after which a stream without a cadence is taken as irregular
LEARN_GIVE_UP = 64
#: periods over which extras and misses are counted
WINDOW_SLOTS = 16
#: extras beyond the misses, in the window, that are evidence
MIN_EXTRAS = 3
#: misses in the window with which the cadence is still intact
MAX_MISSES = 1
#: more extras a slot than this, and any cadence could be picked out of them
MAX_EXTRAS_PER_SLOT = 4
#: how far a met slot follows the frame that met it, and the period the slots
PHASE_GAIN = 0.2
PERIOD_GAIN = 0.02
#: the period followed stays within this fraction of the learned one
PERIOD_RANGE = 0.05
#: slots that must have ended since the first extra before it is judged (a
#: broken cadence shows as misses only when its slots end)
JUDGE_AFTER_SLOTS = 4
#: weight of the newest deviation in the jitter's moving average
JITTER_GAIN = 0.05
TOL_MIN_S = 0.001
TOL_MARGIN_S = 0.0005


class ForeignFrames(ObserverLogic):
    """Extra frames on a periodic id while its producer's cadence goes on
    (see the module's docstring)."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.max_gap = float(p["max_gap_ms"]) / 1e3
        self.min_gap = float(p.get("min_gap_ms") or 0.0) / 1e3
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.period: float | None = None
        self.learned = 0.0
        self.irregular = False
        self._learn: deque[float] = deque(maxlen=LEARN_GAPS)
        self._gaps_seen = 0
        self._last: float | None = None
        self.slot = 0.0       # the current slot's middle
        self.met = False      # whether a frame met it
        self.jitter = 0.0
        self.extras: deque[float] = deque()
        self.misses: deque[float] = deque()
        self.dense_at = -INF  # when the extras were last too many to judge

    # -- input -------------------------------------------------------------
    def feed(self, now: float) -> None:
        if self.period is None:
            self._learning(now)
            return
        period = self.period
        slot = self.slot
        tol = self.tolerance
        if now > slot + tol:  # slots ended: the current one, and any the frame skipped
            passed = int((now - slot - tol) // period) + 1
            if passed > WINDOW_SLOTS:  # a silence: the periodic observer's to see
                self._lock(now)
                return
            missed = passed - 1 + (not self.met)
            if missed:
                self._add(self.misses, now, missed)
            slot += passed * period
            self.slot = slot
            self.met = False
        if now >= slot - tol and not self.met:
            dev = now - slot
            self.met = True
            self.slot = slot + PHASE_GAIN * dev
            if not self.extras:  # the producer's jitter and clock, followed while nothing else is seen
                self.jitter += JITTER_GAIN * (abs(dev) - self.jitter)
                lo, hi = self.learned * (1 - PERIOD_RANGE), self.learned * (1 + PERIOD_RANGE)
                self.period = min(hi, max(lo, period + PERIOD_GAIN * dev))
            return
        self._add(self.extras, now, 1)

    def _add(self, times: deque[float], now: float, n: int) -> None:
        for _ in range(min(n, WINDOW_SLOTS)):
            times.append(now)
        if len(times) > WINDOW_SLOTS * (MAX_EXTRAS_PER_SLOT + 1):
            times.popleft()  # beyond what any judgement needs: memory stays bounded
        self.due = 0.0

    def _learning(self, now: float) -> None:
        last, self._last = self._last, now
        if last is None or self.irregular:
            return
        self._learn.append(now - last)
        self._gaps_seen += 1
        if len(self._learn) < LEARN_GAPS:
            return
        gaps = sorted(self._learn)
        median = gaps[len(gaps) // 2]
        if median > 0 and self.min_gap <= median <= self.max_gap and \
                all(abs(g - median) <= LEARN_SPREAD * median for g in gaps):
            self.period = self.learned = median
            self.jitter = sum(abs(g - median) for g in gaps) / len(gaps) / 2
            self._lock(now)
        elif self._gaps_seen >= LEARN_GIVE_UP:
            self.irregular = True
            self.due = 0.0

    def _lock(self, now: float) -> None:
        self.slot, self.met = now, True
        self.extras.clear()
        self.misses.clear()
        self.due = 0.0

    def resync(self) -> None:
        """The clock jumped (a replayed log): no slot can be carried across
        the jump, so the cadence is learned anew."""
        self._reset(0.0)
        self.due = 0.0

    @property
    def tolerance(self) -> float:
        period = self.period or 0.0
        return min(period / 4, max(TOL_MIN_S, 4 * self.jitter + TOL_MARGIN_S))

    # -- judging -----------------------------------------------------------
    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        period = self.period
        if period is None:
            self.due = INF  # only input can teach it
            if self.irregular:
                return OK, "no steady cadence to tell other frames by (not judged)", now
            return UNKNOWN, "learning the producer's cadence", now
        window = WINDOW_SLOTS * period
        horizon = now - window
        extras, misses = self.extras, self.misses
        while extras and extras[0] <= horizon:
            extras.popleft()
        while misses and misses[0] <= horizon:
            misses.popleft()
        first = min(extras[0] if extras else INF, misses[0] if misses else INF)
        self.due = first + window  # when the oldest leaves the window
        beyond = len(extras) - len(misses)
        if beyond < MIN_EXTRAS:
            return OK, f"cadence of {ms(period)}, no frames beside it", now
        if len(extras) > MAX_EXTRAS_PER_SLOT * WINDOW_SLOTS:
            self.dense_at = now
        if now - self.dense_at < window:  # a flood leaving the window is still no cadence
            self.due = min(self.due, self.dense_at + window)
            return UNKNOWN, (f"{len(extras)} frames beside a cadence of {ms(period)} in {ms(window)}: "
                             "too many to tell the producer's own"), now
        if now - extras[0] < JUDGE_AFTER_SLOTS * period:
            self.due = extras[0] + JUDGE_AFTER_SLOTS * period
            return UNKNOWN, (f"{len(extras)} frames beside a cadence of {ms(period)}: "
                             "watching whether the cadence holds"), now
        if len(misses) > MAX_MISSES:
            return UNKNOWN, (f"{len(extras)} extra frames and {len(misses)} missed slots in {ms(window)}: "
                             "the cadence is broken too"), now
        return VIOLATED, (f"{len(extras)} frames beside the producer's cadence of {ms(period)} "
                          f"in {ms(window)}: another transmitter"), extras[-1]
