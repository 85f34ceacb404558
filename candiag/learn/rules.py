"""The rules that turn measured gaps into an observer's bounds
(docs/learn.md says them in words; the constants are the rules' numbers).

- An id is **periodic** when it has at least :data:`MIN_GAPS` gaps and they
  are regular: p95 at most :data:`SPREAD` x p50, and the mean gap within
  :data:`MEAN_SPREAD` of p50 (as many frames as its period makes: a late
  frame followed at once by the next one is jitter, bursts are not). Any
  other id with enough gaps is **event-driven** (no periodic bound); one
  with fewer is **too rare to judge**.
- Its **max gap** is the larger of :data:`MARGIN` x the p99.9 gap and
  :data:`OBSERVED_MARGIN` x the longest gap seen, rounded up to a whole ms:
  the recording it was learned from is accepted by construction.
- Its **min gap** (babbling) is set only when the traffic is strictly
  periodic, its shortest gap at least :data:`STRICT` x p50: half the
  shortest gap, rounded down to a whole ms (none below 1 ms).
- It **follows SYNC** when at least :data:`MIN_GAPS` of its frames came
  after a SYNC, it sent one frame per SYNC (its frames since the first
  SYNC within :data:`RELIABLE` of the SYNCs they answered: a loaded
  device that answers two SYNCs late with two frames still counts), and
  its median latency
  is at most :data:`PROMPT` of the SYNC period (a frame of its own period
  that only shares SYNC's rate comes anywhere in the cycle); ``within_ms`` is the
  max-gap rule over the latencies from each frame's earliest unanswered
  SYNC, as the conditional observer measures them.
"""

from __future__ import annotations

import math
from enum import Enum

from .bus import TRY_FRAMES, Follow, IdStats
from .stats import GapStats

MIN_GAPS = 20
SPREAD = 3.0
MEAN_SPREAD = 0.25
MARGIN = 3.0
OBSERVED_MARGIN = 1.5
STRICT = 0.5
RELIABLE = 0.1
COVERED = 0.98
PROMPT = 0.25
#: heartbeat consumer time: this many producer periods (docs/model.md's default)
CONSUMER_FACTOR = 3


class Traffic(str, Enum):
    PERIODIC = "periodic"
    EVENT = "event-driven"
    RARE = "too rare to judge"


def traffic(gaps: GapStats) -> Traffic:
    if gaps.count < MIN_GAPS:
        return Traffic.RARE
    p50 = gaps.quantile(0.5)
    if p50 > 0 and gaps.quantile(0.95) <= SPREAD * p50 \
            and abs(gaps.mean / p50 - 1) <= MEAN_SPREAD:
        return Traffic.PERIODIC
    return Traffic.EVENT


def max_gap_ms(gaps: GapStats) -> int:
    """The longest gap an observer allows (see the module's rules)."""
    bound = max(MARGIN * gaps.quantile(0.999), OBSERVED_MARGIN * gaps.max)
    return max(1, math.ceil(bound * 1e3 - 1e-9))


def min_gap_ms(gaps: GapStats) -> int | None:
    """The shortest gap allowed, or None where the traffic is not strictly
    periodic."""
    if gaps.count < MIN_GAPS or gaps.min < STRICT * gaps.quantile(0.5):
        return None
    bound = math.floor(gaps.min * 1e3 / 2 + 1e-6)
    return bound if bound >= 1 else None


def follows(stats: IdStats, trigger: IdStats, follow: Follow, *, whole: bool) -> bool:
    """Whether ``stats``'s id answers ``trigger``'s frames (the module's
    rule); ``whole``: the rule holds only where ``follow`` judged nearly
    every frame of the id (:data:`COVERED` of them, or all but the first
    two tries), as for any trigger but SYNC, which is tried from its first
    frame on."""
    if trigger.gaps.count < MIN_GAPS or not follow.answered:
        return False
    return (follow.single + follow.multi >= MIN_GAPS and not follow.lost
            and abs(follow.judged / follow.answered - 1) <= RELIABLE
            and (not whole or follow.judged >= min(COVERED * stats.frames,
                                                   stats.frames - 2 * TRY_FRAMES))
            and follow.latency.quantile(0.5) <= PROMPT * trigger.gaps.quantile(0.5))


def heartbeat_ms(gaps: GapStats) -> int:
    """The producer time (0x1017) a node's heartbeats keep: the p50 gap to
    a whole ms, or to the nearest 10 ms from 50 ms on where that is within
    3 % (a device's timer runs a little late, its setting is round)."""
    p50 = gaps.quantile(0.5) * 1e3
    tens = round(p50 / 10) * 10
    if p50 >= 50 and abs(p50 - tens) <= 0.03 * tens:
        return tens
    return max(1, round(p50))


def consumer_ms(gaps: GapStats, producer_ms: int) -> int | None:
    """A consumer time above the default of 3 x the producer time where the
    measured gaps need it (the max-gap rule), else None (the default)."""
    needed = max_gap_ms(gaps)
    return needed if needed > CONSUMER_FACTOR * producer_ms else None
