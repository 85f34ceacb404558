"""Gap statistics: the streaming estimate against the exact figures on
random input, its memory bound, and the keys of the health report."""

from __future__ import annotations

import math
import random
import statistics
from types import MappingProxyType

import pytest

from candiag.model.types import Observer, ObserverType
from candiag.observers import Periodic
from candiag.observers.gaps import GapStats


def exact_quantile(values, q):
    ordered = sorted(values)
    return ordered[max(1, math.ceil(q * len(ordered))) - 1]


@pytest.mark.parametrize("seed", range(5))
def test_streaming_gaps_match_the_exact_statistics(seed):
    rng = random.Random(seed)
    # a 10 ms period with jitter, a few late frames and a burst
    gaps = [max(0.0, rng.gauss(0.010, 0.0005)) for _ in range(20_000)]
    gaps += [rng.uniform(0.05, 0.5) for _ in range(300)] + [0.0] * 50
    rng.shuffle(gaps)
    stats = GapStats()
    for gap in gaps:
        stats.add(gap)
    assert stats.n == len(gaps)
    assert stats.low == min(gaps) and stats.high == max(gaps)
    assert stats.mean == pytest.approx(statistics.fmean(gaps), rel=1e-9)
    assert stats.std == pytest.approx(statistics.pstdev(gaps), rel=1e-6)
    for q in (0.5, 0.99):
        assert stats.quantile(q) == pytest.approx(exact_quantile(gaps, q), rel=0.011), q


def test_memory_is_bounded_whatever_the_gaps():
    rng = random.Random(1)
    stats = GapStats()
    for _ in range(100_000):  # gaps over 30 orders of magnitude, and absurd ones
        stats.add(10 ** rng.uniform(-15, 15))
    stats.add(float("1e300"))
    assert len(stats.bins) <= 2300
    assert stats.quantile(1.0) == stats.high == 1e300


def test_no_gap_gives_none_and_one_gap_gives_it():
    stats = GapStats()
    assert stats.quantile(0.5) is None
    assert set(stats.to_json().values()) == {None}
    stats.add(0.02)
    assert stats.to_json() == {"gap_min_ms": 20.0, "gap_mean_ms": 20.0, "gap_max_ms": 20.0,
                               "gap_p50_ms": 20.0, "gap_p99_ms": 20.0, "gap_std_ms": 0.0}


def test_periodic_reports_them_and_measures_no_gap_across_a_resync():
    spec = Observer("o", ObserverType.PERIODIC_FRAME, connection="c",
                    params=MappingProxyType({"max_gap_ms": 100, "min_gap_ms": 5}))
    o = Periodic(spec, "frame")
    o.reset(0.0)
    for i in range(1, 11):
        o.feed(i * 0.01)
    o.resync()  # the clock jumped: the next frame is seen, its gap not taken
    o.feed(0.1)
    for i in range(1, 6):
        o.feed(0.1 + i * 0.02)
    gaps = o.gaps()
    assert gaps["count"] == 16
    assert gaps["gap_min_ms"] == pytest.approx(10.0) and gaps["gap_max_ms"] == pytest.approx(20.0)
    assert gaps["gap_mean_ms"] == pytest.approx((9 * 10 + 5 * 20) / 14, abs=1e-3)
    assert gaps["gap_p50_ms"] == pytest.approx(10.0, rel=0.011)
    assert gaps["gap_p99_ms"] == pytest.approx(20.0, rel=0.011)
    assert o.ewma is not None and o.ewma > 0.005  # no 0 ms gap made it babbling


def test_the_health_report_gives_them_per_watched_id(robot):
    import can

    from candiag.monitor import Monitor
    from candiag.observers.frames import routers_for
    from candiag.report import build_report

    monitor = Monitor(robot)
    monitor.reset(0.0)
    router = routers_for(robot, monitor.logics)["can0"]
    t = 0.0
    for i in range(200):  # SYNC every 20 ms, every tenth one 30 ms late
        t += 0.05 if i % 10 == 9 else 0.02
        router.route(t, can.Message(arbitration_id=0x080, dlc=0, is_extended_id=False))
        router.route(t, can.Message(arbitration_id=0x123, dlc=0, is_extended_id=False))
    report = build_report(robot, monitor.logics, t, routers={"can0": router}, started=0.0)
    ids = {entry["id"]: entry for entry in report["buses"][0]["ids"]}
    sync = ids["0x080"]
    assert sync["gap_min_ms"] == pytest.approx(20.0) and sync["gap_max_ms"] == pytest.approx(50.0)
    assert sync["gap_p50_ms"] == pytest.approx(20.0, rel=0.011)
    assert sync["gap_p99_ms"] == pytest.approx(50.0, rel=0.011)
    exact = [0.05 if i % 10 == 9 else 0.02 for i in range(1, 200)]
    assert sync["gap_std_ms"] == pytest.approx(statistics.pstdev(exact) * 1e3, abs=1e-3)
    assert "gap_p50_ms" not in ids["0x123"]  # not watched: counted only
