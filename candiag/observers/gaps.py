"""Gap statistics of a periodic stream (pure), in constant memory.

min, max, mean and the standard deviation are exact (sums of the gaps
shifted by the first one, which keeps the variance exact where gaps are
alike); p50 and p99 come from a histogram of log-spaced bins,
:data:`BINS_PER_E` bins per factor e, so a quantile is within about 1 % of
the exact one whatever the number of gaps. Gaps are clamped to
[:data:`LOWEST_S`, :data:`HIGHEST_S`]: the histogram never has more than
about 2,300 bins, and a periodic stream fills a few dozen.
"""

from __future__ import annotations

from math import ceil, exp, log, sqrt

#: bins per factor e: a bin is 2 % wide, its middle within 1 % of any gap in it
BINS_PER_E = 50
LOWEST_S = 1e-9
HIGHEST_S = 1e10
#: bin numbers start at 0 for LOWEST_S (so int() is floor())
_OFFSET = -log(LOWEST_S) * BINS_PER_E
_TOP = int(log(HIGHEST_S) * BINS_PER_E + _OFFSET)


class GapStats:
    """Streaming statistics of the gaps fed to :meth:`add` (seconds)."""

    __slots__ = ("n", "shift", "s1", "s2", "low", "high", "bins")

    def __init__(self) -> None:
        self.n = 0
        self.shift = 0.0  # the first gap
        self.s1 = 0.0     # sum of (gap - shift)
        self.s2 = 0.0     # sum of (gap - shift)²
        self.low = float("inf")
        self.high = 0.0
        self.bins: dict[int, int] = {}

    def add(self, gap: float) -> None:
        """On every periodic frame: kept to a few operations."""
        if not self.n:
            self.shift = gap
        self.n += 1
        d = gap - self.shift
        self.s1 += d
        self.s2 += d * d
        if gap < self.low:
            self.low = gap
        if gap > self.high:
            self.high = gap
        b = int(log(gap) * BINS_PER_E + _OFFSET) if gap > LOWEST_S else 0
        if b > _TOP:
            b = _TOP
        bins = self.bins
        bins[b] = bins.get(b, 0) + 1

    @property
    def mean(self) -> float:
        return self.shift + self.s1 / self.n if self.n else 0.0

    @property
    def std(self) -> float:
        """The population standard deviation."""
        if not self.n:
            return 0.0
        return sqrt(max(0.0, self.s2 - self.s1 * self.s1 / self.n) / self.n)

    def quantile(self, q: float) -> float | None:
        """The gap below which a share ``q`` of the gaps lie (the middle of
        its bin, within the exact min and max; the max itself for the
        last rank); None without gaps."""
        if not self.n:
            return None
        rank = max(1, ceil(q * self.n))
        if rank >= self.n:
            return self.high
        seen = 0
        for b in sorted(self.bins):
            seen += self.bins[b]
            if seen >= rank:
                return min(max(exp((b + 0.5 - _OFFSET) / BINS_PER_E), self.low), self.high)
        return self.high  # not reached: the counts add up to n

    def to_json(self) -> dict:
        """The report's keys, in milliseconds (None without gaps)."""
        def ms(value: float | None) -> float | None:
            return round(value * 1e3, 3) if value is not None and self.n else None
        return {"gap_min_ms": ms(self.low), "gap_mean_ms": ms(self.mean), "gap_max_ms": ms(self.high),
                "gap_p50_ms": ms(self.quantile(0.5)), "gap_p99_ms": ms(self.quantile(0.99)),
                "gap_std_ms": ms(self.std)}
