"""Gap statistics of a periodic stream (pure), in constant memory.

min, max, mean and the standard deviation are exact (Welford's streaming
update); p50 and p99 come from a histogram of log-spaced bins,
:data:`BINS_PER_E` bins per factor e, so a quantile is within about 1 % of
the exact one whatever the number of gaps. Gaps are clamped to
[:data:`LOWEST_S`, :data:`HIGHEST_S`]: the histogram never has more than
about 2,300 bins, and a periodic stream fills a few dozen.
"""

from __future__ import annotations

from math import ceil, exp, floor, log, sqrt

#: bins per factor e: a bin is 2 % wide, its middle within 1 % of any gap in it
BINS_PER_E = 50
LOWEST_S = 1e-9
HIGHEST_S = 1e10
_LOW_BIN = floor(log(LOWEST_S) * BINS_PER_E)
_HIGH_BIN = floor(log(HIGHEST_S) * BINS_PER_E)


class GapStats:
    """Streaming statistics of the gaps fed to :meth:`add` (seconds)."""

    __slots__ = ("n", "mean", "m2", "low", "high", "bins")

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0
        self.m2 = 0.0
        self.low = float("inf")
        self.high = 0.0
        self.bins: dict[int, int] = {}

    def add(self, gap: float) -> None:
        n = self.n + 1
        self.n = n
        delta = gap - self.mean
        self.mean += delta / n
        self.m2 += delta * (gap - self.mean)
        if gap < self.low:
            self.low = gap
        if gap > self.high:
            self.high = gap
        b = floor(log(gap) * BINS_PER_E) if gap > LOWEST_S else _LOW_BIN
        if b > _HIGH_BIN:
            b = _HIGH_BIN
        bins = self.bins
        bins[b] = bins.get(b, 0) + 1

    @property
    def std(self) -> float:
        """The population standard deviation."""
        return sqrt(self.m2 / self.n) if self.n else 0.0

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
                return min(max(exp((b + 0.5) / BINS_PER_E), self.low), self.high)
        return self.high  # not reached: the counts add up to n

    def to_json(self) -> dict:
        """The report's keys, in milliseconds (None without gaps)."""
        def ms(value: float | None) -> float | None:
            return round(value * 1e3, 3) if value is not None and self.n else None
        return {"gap_min_ms": ms(self.low), "gap_mean_ms": ms(self.mean), "gap_max_ms": ms(self.high),
                "gap_p50_ms": ms(self.quantile(0.5)), "gap_p99_ms": ms(self.quantile(0.99)),
                "gap_std_ms": ms(self.std)}
