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

- **Learning**: the first :data:`LEARN_GAPS` gaps give the period (the
  median of the mean gap between every two of their frames: late frames
  count for nothing, where the mean of the gaps takes in the lateness of
  the first or the last) and the jitter, if they are alike (within :data:`LEARN_SPREAD`
  of the median) and within the observer's bounds; else it learns on.
  After :data:`LEARN_GIVE_UP` gaps without a cadence the stream is
  irregular (an event-driven frame): nothing beside a cadence can be told,
  and the observer is ``ok`` with a detail that says so.
- **Slots**: each period has a slot, a window of the tolerance either side
  of where the producer's frame is due (four times its jitter plus half a
  millisecond, at least 1 ms, at most a quarter of the period). The first
  frame in the window is the slot's; any other frame, in the window or
  between windows, is an *extra*. A slot is *hit* where a frame in it came
  within the producer's own jitter (three times it plus 0.2 ms); else it is
  a *miss*. The slots follow the producer's clock: the period by each hit
  (:data:`PERIOD_GAIN`, within :data:`PERIOD_RANGE` of the learned one), the
  phase a little (:data:`PHASE_GAIN`), by the slot's frame where it was the
  only one in the window and hit, or where no extras are about (another's
  frames must not pull the slots).
- **Judging**: a late frame makes a miss and an extra, so the evidence is
  the extras beyond the misses, over the last :data:`WINDOW_SLOTS`
  periods. With :data:`MIN_EXTRAS` of them it waits until that many
  periods have passed since the first (no snapshot is stable meanwhile:
  ``deciding_until``), then it is *violated* where enough of those slots
  were hit: the cadence intact (at least :data:`HIT_FLOOR` of them, and
  :data:`HIT_OVER_CHANCE` more than frames as many as the extras could
  hit, however placed; once violated, :data:`HIT_STAY_MARGIN` less), and
  *unknown* where they were not
  (the producer's own babbling: its cadence is gone, so its frames cannot
  be told from another's), or where the extras are denser than
  :data:`MAX_EXTRAS_PER_SLOT` a period (a babbling idiot: any cadence
  could be picked out of them; that lasts a window after the flood).
  Otherwise *ok*.
- Where a CANopen node produces the frame (the loader's ``node`` and
  ``silent_in``), the node's heartbeats are read too: frames between two
  heartbeats that both give a state in which the node never sends the
  frame were another's, and :data:`MIN_SILENT_FRAMES` of them within
  ``WINDOW_SLOTS`` times the observer's ``max_gap_ms`` violate it at once,
  before any cadence is judged (the agent resetting a node while another
  transmitter goes on at its PDO's id shows it in a heartbeat's time).
- A silence of more than the window ends the cadence (that is the periodic
  observer's fault to see); the next frames lock on again. So do slots
  that missed more than half the window while the extras are no more than
  the misses (a jittery producer the slots lost: no other's frames).

What it cannot tell: a producer that sends twice a period, on time, reads
as another transmitter beside it. It is then reported, not repaired: the
diagnosis names a component that is never restarted. Fewer than
:data:`MIN_EXTRAS` extra frames a window are not judged.
"""

from __future__ import annotations

from collections import deque

from ..model.types import NMTState, Observer, ObserverState
from .base import INF, OK, UNKNOWN, VIOLATED, ObserverLogic, ms
from .canopen import nmt_state

#: gaps that the period is learned from
LEARN_GAPS = 8
#: a gap of a cadence is within this fraction of the median gap
LEARN_SPREAD = 0.25
#: gaps after which a stream without a cadence is taken as irregular
LEARN_GIVE_UP = 64
#: periods over which extras and slots are counted
WINDOW_SLOTS = 32
#: extras beyond the misses, in the window, that are evidence
MIN_EXTRAS = 6
#: the share of the window's slots hit for the cadence to be intact, at
#: least, to become violated (a loaded machine delays a producer now and
#: then) and, above what the extras would hit by chance, what it takes; a
#: violation stays while HIT_STAY_MARGIN less is hit
HIT_FLOOR = 0.75
HIT_OVER_CHANCE = 0.3
HIT_STAY_MARGIN = 0.1
#: more extras a period than this, and any cadence could be picked out of them
MAX_EXTRAS_PER_SLOT = 4
#: how far the next slot follows the closest frame of this one
PHASE_GAIN = 0.2
#: how far the period follows the producer's clock, and within what of the learned one
PERIOD_GAIN = 0.02
PERIOD_RANGE = 0.05
#: weight of the newest deviation in the jitter's moving average
JITTER_GAIN = 0.05
#: frames sent where the producing node never sends them (between two of its
#: heartbeats that both gave such a state) that are evidence, within a window
MIN_SILENT_FRAMES = 2
TOL_MIN_S = 0.001
TOL_MARGIN_S = 0.0005
HIT_MIN_S = 0.0005
HIT_MARGIN_S = 0.0002


def _tolerance(period: float | None, jitter: float) -> float:
    """A slot's window either side: min(period / 4, max(TOL_MIN_S, 4 *
    jitter + TOL_MARGIN_S)), written out: on every frame, where the
    built-ins min and max (and the properties) made a locked feed cost
    2.3 µs, warm, against 1.1 now."""
    wide = 4 * jitter + TOL_MARGIN_S
    wide = wide if wide > TOL_MIN_S else TOL_MIN_S
    quarter = (period or 0.0) / 4
    return wide if wide < quarter else quarter


def _hit_band(tolerance: float, jitter: float) -> float:
    """A hit's band either side: min(tolerance, max(HIT_MIN_S, 3 * jitter
    + HIT_MARGIN_S)), written out as :func:`_tolerance` is."""
    band = 3 * jitter + HIT_MARGIN_S
    band = band if band > HIT_MIN_S else HIT_MIN_S
    return band if band < tolerance else tolerance


def _median_slope(gaps: "deque[float] | list[float]") -> float:
    """The period of the frames ``gaps`` apart: the median, over every two
    of the frames, of the time between them over the periods between them
    (Theil and Sen's estimator of a line's slope). Frames late or early are
    outliers to it up to some three in ten; the mean of the gaps, the span
    over their count, takes in all of a late first or last frame (the
    robot's SYNC, 2 ms late every fifth period, gave 19.6-20.5 ms for 20)."""
    times = [0.0]
    for gap in gaps:
        times.append(times[-1] + gap)
    slopes = sorted((times[j] - times[i]) / (j - i)
                    for i in range(len(times)) for j in range(i + 1, len(times)))
    mid = len(slopes) // 2
    return slopes[mid] if len(slopes) % 2 else (slopes[mid - 1] + slopes[mid]) / 2


class ForeignFrames(ObserverLogic):
    """Extra frames on a periodic id while its producer's cadence goes on
    (see the module's docstring)."""

    def __init__(self, spec: Observer) -> None:
        super().__init__(spec)
        p = spec.params
        self.max_gap = float(p["max_gap_ms"]) / 1e3
        self.min_gap = float(p.get("min_gap_ms") or 0.0) / 1e3
        #: where a CANopen node produces the frame: the NMT states in which it
        #: never sends it (the loader's ``silent_in``), told by its heartbeats
        self.node = p.get("node")
        self.silent_in = frozenset(NMTState(s) for s in p.get("silent_in") or ())
        self._reset(0.0)

    def _reset(self, now: float) -> None:
        self.period: float | None = None
        self.learned = 0.0
        self.irregular = False
        self._learn: deque[float] = deque(maxlen=LEARN_GAPS)
        self._gaps_seen = 0
        self._last: float | None = None
        self.slot = 0.0          # the current slot's middle
        self.in_slot = 0         # frames in its window so far
        self.closest = INF       # the deviation of the closest of them
        self.jitter = 0.0
        #: the last WINDOW_SLOTS slots, hit (True) or missed
        self.slots: deque[bool] = deque(maxlen=WINDOW_SLOTS)
        self.missed = 0          # misses in ``slots``
        self.extras: deque[float] = deque()
        #: every frame of about the last window (for finding a lost cadence)
        self.recent: deque[float] = deque(maxlen=WINDOW_SLOTS * (MAX_EXTRAS_PER_SLOT + 1))
        self._search_after = -INF
        self.dense_at = -INF     # when the extras were last too many to judge
        self.node_state: NMTState | None = None  # the producing node's, by its last heartbeat
        self._unconfirmed = 0    # frames since it, where it said a silent state
        #: frames the node cannot have sent (confirmed by the next heartbeat)
        self.impossible: deque[float] = deque(maxlen=WINDOW_SLOTS * (MAX_EXTRAS_PER_SLOT + 1))
        #: a window after the extras beyond the misses reached MIN_EXTRAS (-INF:
        #: they are fewer): until then it is deciding, after it it judges
        self.deciding_until = -INF

    # -- input -------------------------------------------------------------
    def heartbeat(self, now: float, data: bytes) -> None:
        """The producing node's heartbeat: frames since the one before, where
        both say a state in which the node never sends this frame, were
        another's (the node was there before and after them)."""
        state = nmt_state(data)
        if state is None:
            return
        if self._unconfirmed and state in self.silent_in:
            for _ in range(min(self._unconfirmed, self.impossible.maxlen or 0)):
                self.impossible.append(now)
            self.due = 0.0
        self._unconfirmed = 0
        self.node_state = state

    def feed(self, now: float) -> None:
        if self.node_state in self.silent_in:
            self._unconfirmed += 1
        if self.period is None:
            self._learning(now)
            return
        tol = _tolerance(self.period, self.jitter)
        if now > self.slot + tol:  # slots ended: the current one, and any the frame skipped
            passed = int((now - self.slot - tol) // self.period) + 1
            if passed > WINDOW_SLOTS:  # a silence: the periodic observer's to see
                self._lock(now)
                return
            self._close(passed, tol)
            if self.missed > WINDOW_SLOTS // 2:
                if len(self.extras) < self.missed + MIN_EXTRAS:
                    self._lock(now)  # the slots lost a cadence that goes on (late frames, no others): again
                    self.recent.append(now)
                    return
                self._find_cadence(now)  # lost among others' frames: where is it now?
        self.recent.append(now)
        slot = self.slot
        if now >= slot - tol:
            self.in_slot += 1
            if abs(now - slot) < abs(self.closest):
                self.closest = now - slot
            if self.in_slot == 1:
                return
        extras = self.extras
        extras.append(now)
        horizon = now - WINDOW_SLOTS * self.period
        while extras[0] <= horizon or len(extras) > WINDOW_SLOTS * (MAX_EXTRAS_PER_SLOT + 1):
            extras.popleft()  # out of the window, or beyond what any judgement needs
        if self.deciding_until == -INF and len(extras) - self.missed >= MIN_EXTRAS:
            # the evidence starts: judged once a window of slots has passed
            self.deciding_until = now + WINDOW_SLOTS * self.period
        self.due = 0.0

    def _close(self, passed: int, tol: float) -> None:
        """The current slot ended, and ``passed - 1`` more with no frame
        (``tol``: the tolerance, as the frame found it)."""
        period, dev = self.period, self.closest
        assert period is not None
        hit = abs(dev) <= _hit_band(tol, self.jitter)
        slots = self.slots
        for outcome in (hit,) if passed == 1 else (hit, *([False] * min(passed - 1, WINDOW_SLOTS))):
            if len(slots) == WINDOW_SLOTS and not slots[0]:
                self.missed -= 1
            slots.append(outcome)
            self.missed += not outcome
        alone = self.in_slot == 1  # two in the window: which is the producer's is not known
        if hit and alone:  # the producer's frame: the slots follow its clock
            lo, hi = self.learned * (1 - PERIOD_RANGE), self.learned * (1 + PERIOD_RANGE)
            period += PERIOD_GAIN * dev  # min(hi, max(lo, period)), written out:
            period = period if period > lo else lo
            self.period = period = period if period < hi else hi
        if alone and not self.extras:  # its jitter, while nothing else is about
            self.jitter += JITTER_GAIN * (abs(dev) - self.jitter)
        # the phase: a cadence alone in the window (the producer's or another's)
        # keeps the slots, and so does a frame within the producer's jitter
        # among others' (not the period: another's steady cadence would pull it)
        if alone or hit:
            self.slot += PHASE_GAIN * dev
        self.slot += passed * period
        self.in_slot, self.closest = 0, INF
        if not hit or passed > 1:
            self.due = 0.0

    def _find_cadence(self, now: float) -> None:
        """The slots missed most of the window while other frames came: the
        phase (modulo the period) that the most recent frames keep, within
        the hit band, is the cadence again where it holds most slots (the
        producer's, or another's as steady, which is as good: either is a
        cadence with frames beside it). Tried once in a quarter window."""
        period = self.period
        assert period is not None
        if now < self._search_after:
            return
        self._search_after = now + WINDOW_SLOTS * period / 4
        horizon = now - WINDOW_SLOTS * period
        phases = sorted(t % period for t in self.recent if t > horizon)
        if not phases:
            return
        width = 2 * self.hit_band
        ring = phases + [p + period for p in phases]
        best, best_at, j = 0, 0.0, 0
        for i, p in enumerate(phases):
            if j < i:
                j = i
            while j + 1 < len(ring) and ring[j + 1] - p <= width:
                j += 1
            if j - i + 1 > best:
                best, best_at = j - i + 1, (p + ring[j]) / 2
        if best < HIT_FLOOR * WINDOW_SLOTS:
            return
        self.slot = best_at + round((now - best_at) / period) * period
        self.in_slot, self.closest = 0, INF
        self.slots.clear()
        self.missed = 0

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
            self.period = self.learned = _median_slope(self._learn)
            self.jitter = sum(abs(g - median) for g in gaps) / len(gaps) / 2
            self._lock(now)
        elif self._gaps_seen >= LEARN_GIVE_UP:
            self.irregular = True
            self.due = 0.0

    def _lock(self, now: float) -> None:
        """This frame is the producer's: its slot is the first."""
        self.slot, self.in_slot, self.closest = now, 1, 0.0
        self.slots.clear()
        self.missed = 0
        self.extras.clear()
        self.deciding_until = -INF
        self.due = 0.0

    def resync(self) -> None:
        """The clock jumped (a replayed log): no slot can be carried across
        the jump, so the cadence is learned anew."""
        self._reset(0.0)
        self.due = 0.0

    @property
    def tolerance(self) -> float:
        return _tolerance(self.period, self.jitter)

    @property
    def hit_band(self) -> float:
        return _hit_band(self.tolerance, self.jitter)

    # -- judging -----------------------------------------------------------
    def evaluate(self, now: float) -> tuple[ObserverState, str, float]:
        impossible = self.impossible
        if impossible:
            hold = WINDOW_SLOTS * self.max_gap
            while impossible and impossible[0] <= now - hold:
                impossible.popleft()
            if len(impossible) >= MIN_SILENT_FRAMES:
                self.due = impossible[0] + hold
                state = self.node_state.value if self.node_state is not None else "silent"
                return VIOLATED, (f"{len(impossible)} frames while {self.node} was {state}, where it "
                                  "never sends them: another transmitter"), impossible[-1]
        period = self.period
        if period is None:
            self.due = INF  # only input can teach it
            if self.irregular:
                return OK, "no steady cadence to tell other frames by (not judged)", now
            return UNKNOWN, "learning the producer's cadence", now
        window = WINDOW_SLOTS * period
        extras = self.extras
        while extras and extras[0] <= now - window:
            extras.popleft()
        self.due = extras[0] + window if extras else INF  # when the oldest leaves
        # slots that ended since the last frame were missed, as the next frame will tell
        ended = 0
        if extras and now > self.slot + self.tolerance:
            ended = int((now - self.slot - self.tolerance) // period)
            self.due = min(self.due, self.slot + self.tolerance + (ended + 1) * period)
        missed = min(WINDOW_SLOTS, self.missed + ended)
        if len(extras) - missed < MIN_EXTRAS:
            self.deciding_until = -INF
            return OK, f"cadence of {ms(period)}, no frames beside it", now
        if len(extras) > MAX_EXTRAS_PER_SLOT * WINDOW_SLOTS:
            self.dense_at = now
        if now - self.dense_at < window:  # a flood leaving the window is still no cadence
            self.due = min(self.due, self.dense_at + window)
            return UNKNOWN, (f"{len(extras)} frames beside a cadence of {ms(period)} in {ms(window)}: "
                             "too many to tell the producer's own"), now
        if now < self.deciding_until:
            self.due = min(self.due, self.deciding_until)
            return UNKNOWN, (f"{len(extras)} frames beside a cadence of {ms(period)}: "
                             "watching whether the cadence holds"), now
        hits = min(len(self.slots) + ended, WINDOW_SLOTS) - missed
        # the most of the slots that frames as many as the extras, however
        # placed, could hit: each covers a band's width of the time
        chance = min(1.0, 2.0 * self.hit_band * len(extras) / window)
        need = max(HIT_FLOOR, chance + HIT_OVER_CHANCE) - (HIT_STAY_MARGIN if self.state is VIOLATED else 0.0)
        if hits >= need * WINDOW_SLOTS:
            return VIOLATED, (f"{len(extras)} frames beside the producer's cadence of {ms(period)} "
                              f"in {ms(window)}: another transmitter"), now
        return UNKNOWN, (f"{len(extras)} extra frames and {missed} of {min(len(self.slots) + ended, WINDOW_SLOTS)} slots "
                         f"missed in {ms(window)}: the producer's cadence is broken too"), now
