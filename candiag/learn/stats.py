"""Streaming statistics of gaps (seconds between two things): count, min,
max, mean and quantiles in constant memory, whatever the recording's length.

Quantiles come from a histogram of logarithmic buckets, each 1 % wider
than the one before (from 1 us up), so a quantile is known to within 1 %
and a day-long gap needs about 2,500 buckets at most. A quantile is the
upper edge of its bucket: never below the true value, which is the safe
side for a bound on the longest gap.
"""

from __future__ import annotations

import math

#: relative width of a bucket
RATIO = 1.01
_LOG_RATIO = math.log(RATIO)
#: gaps below this (1 us) share bucket 0
FLOOR_S = 1e-6
_SCALE = 1 / _LOG_RATIO
_OFFSET = 1 - math.log(FLOOR_S) * _SCALE  # bucket i > 0 holds FLOOR * RATIO**(i-1) .. FLOOR * RATIO**i
_log = math.log


class GapStats:
    """Gaps fed one at a time (:meth:`add`); nothing kept per gap."""

    __slots__ = ("count", "min", "max", "total", "_buckets")

    def __init__(self) -> None:
        self.count = 0
        self.min = math.inf
        self.max = 0.0
        self.total = 0.0
        self._buckets: dict[int, int] = {}

    def add(self, gap: float) -> None:
        self.count += 1
        self.total += gap
        if gap < self.min:
            self.min = gap
        if gap > self.max:
            self.max = gap
        index = int(_log(gap) * _SCALE + _OFFSET) if gap > FLOOR_S else 0
        buckets = self._buckets
        buckets[index] = buckets.get(index, 0) + 1

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else 0.0

    def quantile(self, q: float) -> float:
        """The q-quantile (0 <= q <= 1), at most 1 % above the true one and
        never above the largest gap; 0.0 with no gap."""
        if not self.count:
            return 0.0
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for index in sorted(self._buckets):
            seen += self._buckets[index]
            if seen >= rank:
                upper = FLOOR_S if index == 0 else FLOOR_S * RATIO ** index
                return min(max(upper, self.min), self.max)
        return self.max  # pragma: no cover - rank <= count

    def summary_ms(self) -> str:
        """``count=N p50=.. p99=.. max=..`` in ms, for a bound's comment."""
        return (f"count={self.count} p50={self.quantile(0.5) * 1e3:.1f} "
                f"p99={self.quantile(0.99) * 1e3:.1f} max={self.max * 1e3:.1f} ms")
