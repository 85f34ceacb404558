"""Readers that sleep between batches: frames keep their real arrival times,
the source says up to when it has delivered (its horizon), the monitor
evaluates and settles there, and a flush ends the sleep."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from candiag.bus.source import FrameSource
from candiag.model.types import ObserverState
from candiag.monitor import MAX_LAG_S, Monitor
from candiag.observers.frames import routers_for

SYNC = 0x080


def wait_until(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


@pytest.fixture
def virtual(robot):
    """A FrameSource on a virtual channel of its own, a sender on it, the
    robot's observers."""
    channel = f"horizon-{uuid.uuid4().hex[:8]}"
    monitor = Monitor(robot)
    router = routers_for(robot, monitor.logics)["can0"]
    monitor.reset(time.monotonic())
    lock = threading.Lock()
    sender = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sources = []

    def make(coalesce_s: float, beat_phase_s: float | None = None) -> FrameSource:
        source = FrameSource(robot, "can0", router, lock, coalesce_s=coalesce_s,
                             factory=lambda **kw: can.Bus(**{**kw, "channel": channel}),
                             beat_phase_s=beat_phase_s)
        sources.append(source)
        source.start()
        assert wait_until(lambda: source.bus is not None)
        return source

    yield make, sender, monitor, router
    for source in sources:
        source.stop()
    sender.shutdown()


def _sync() -> can.Message:
    return can.Message(arbitration_id=SYNC, data=b"", is_extended_id=False)


def test_a_batch_keeps_the_gaps_the_frames_arrived_with(virtual) -> None:
    """Eight SYNCs 10 ms apart, all read in one batch after the reader's
    sleep: stamped with the read time they would be 0 ms apart, babbling
    (min gap 5 ms); with their own stamps they are what they were."""
    make, sender, monitor, router = virtual
    source = make(coalesce_s=0.3)
    sender.send(_sync())
    assert wait_until(lambda: router.stats.frames == 1)  # the reader now sleeps 0.3 s
    time.sleep(0.02)
    for _ in range(8):
        sender.send(_sync())
        time.sleep(0.01)
    assert router.stats.frames == 1  # all eight wait for the next batch
    assert wait_until(lambda: router.stats.frames == 9, timeout=1.0)
    sync = monitor.logics["sync"]
    assert sync.gap_min >= 0.007  # not the 0 ms of a batch read at once
    assert sync.ewma is not None and sync.ewma > sync.min_gap
    state, detail, _ = sync.evaluate(sync.last + 0.001)  # just after the last one
    assert state is ObserverState.OK, detail


def test_the_horizon_holds_while_frames_wait_and_a_flush_reads_them(virtual) -> None:
    make, sender, monitor, router = virtual
    source = make(coalesce_s=0.5)
    sender.send(_sync())
    assert wait_until(lambda: router.stats.frames == 1)
    held = source.horizon
    time.sleep(0.05)
    sent_at = time.monotonic()
    sender.send(_sync())
    time.sleep(0.02)
    assert router.stats.frames == 1
    assert source.horizon == held < sent_at  # the unread frame is after the horizon
    source.flush()
    assert wait_until(lambda: router.stats.frames == 2, timeout=0.1)  # not the 0.5 s sleep
    assert wait_until(lambda: source.horizon >= sent_at, timeout=0.1)


def test_frames_received_during_the_agents_stall_are_skipped(virtual) -> None:
    make, sender, monitor, router = virtual
    source = make(coalesce_s=0.5)
    sender.send(_sync())
    assert wait_until(lambda: router.stats.frames == 1)  # the reader now sleeps 0.5 s
    for _ in range(9):  # received while nobody looked (the agent stopped)
        sender.send(_sync())
    source.skip_before(time.monotonic())  # the agent looks again
    source.flush()
    assert wait_until(lambda: source.skipped == 9, timeout=1.0)
    assert router.stats.frames == 1  # not routed: no burst of SYNCs stamped when read
    for _ in range(3):
        sender.send(_sync())
    source.flush()
    assert wait_until(lambda: router.stats.frames == 4, timeout=1.0)
    assert source.skipped == 9


def test_without_coalescing_the_horizon_is_now(virtual) -> None:
    make, sender, monitor, router = virtual
    source = make(coalesce_s=0.0)
    sender.send(_sync())
    assert wait_until(lambda: router.stats.frames == 1)
    before = time.monotonic()
    assert source.horizon >= before


def test_a_bad_coalesce_time_is_refused(robot) -> None:
    monitor = Monitor(robot)
    router = routers_for(robot, monitor.logics)["can0"]
    with pytest.raises(Exception, match="coalesce_s"):
        FrameSource(robot, "can0", router, threading.Lock(), coalesce_s=-0.1)


# -- the monitor at the horizon (a fake clock) ----------------------------------------
def test_observers_are_evaluated_at_their_sources_horizon(robot) -> None:
    monitor = Monitor(robot)
    monitor.reset(0.0)
    sync = monitor.logics["sync"]
    horizon = [0.0]
    monitor.set_horizons([(lambda: horizon[0], ["sync"])])
    for i in range(10):
        sync.feed(i * 0.02)
    horizon[0] = 0.18
    monitor.tick(0.2)
    assert sync.state is ObserverState.OK
    # the SYNCs stop at 0.18; max gap 60 ms: overdue at 0.24 by the clock,
    # but the source has delivered only up to 0.2: nothing missing yet
    horizon[0] = 0.2
    assert [c for c in monitor.tick(0.3) if c.observer == "sync"] == []
    assert sync.state is ObserverState.OK
    horizon[0] = 0.3
    (change,) = [c for c in monitor.tick(0.3) if c.observer == "sync"]
    assert change.state is ObserverState.VIOLATED and change.at == pytest.approx(0.24)
    assert "sync" in monitor.violated()


def test_settling_waits_for_the_horizon_and_a_hung_source_is_capped(robot) -> None:
    monitor = Monitor(robot, settle_s=0.5)
    monitor.reset(0.0)
    horizon = [0.0]
    monitor.set_horizons([(lambda: horizon[0], ["sync"])])
    horizon[0] = 1.4
    monitor.tick(1.6)
    monitor.last_change = 1.0
    assert monitor.settled_by_clock(1.6) and not monitor.stable(1.6)
    assert not monitor.delivered(1.6)
    horizon[0] = 1.55
    assert not monitor.tick(1.6)
    assert monitor.stable(1.6)
    horizon[0] = 0.0  # a reader that hangs holds its observers at most MAX_LAG_S
    assert monitor.horizon(5.0) == pytest.approx(5.0 - MAX_LAG_S)
    monitor.tick(5.0)
    assert monitor.stable(5.0)


def test_what_a_reader_delivers_after_a_tick_is_not_stable_before_a_tick_judged_it(robot) -> None:
    """An observer deciding until 1.5 (the foreign transmitter's twin
    watching a window of slots); the tick judged the reader's observers up
    to 1.45; the reader then delivers up to 1.55. Its horizon is past the
    decision, its observers are not: stable only after the next tick (the
    diagnosis once came between the two, the twin undecided, and the
    healthy drive was reset)."""
    monitor = Monitor(robot, settle_s=0.5)
    monitor.reset(0.0)
    horizon = [1.45]
    monitor.set_horizons([(lambda: horizon[0], ["sync"])])
    monitor.tick(1.6)
    monitor.last_change, monitor.deciding_until = 0.9, 1.5
    assert not monitor.stable(1.6) and not monitor.delivered(1.6)
    horizon[0] = 1.55  # (delivered outside the lock, after the tick)
    assert monitor.delivered(1.6)  # what the agent's flush waits for: a tick is due
    assert not monitor.stable(1.6)
    assert monitor.judged(1.6) == pytest.approx(1.45)
    monitor.tick(1.6)
    assert monitor.judged(1.6) == pytest.approx(1.55)
    assert monitor.stable(1.6)


def test_the_monitor_collects_the_notices_of_heartbeat_and_emcy_observers(robot) -> None:
    monitor = Monitor(robot)
    monitor.reset(0.0)
    monitor.logics["drive_heartbeat"].feed(0.1, bytes([0x05]))
    monitor.logics["drive_heartbeat"].feed(0.2, bytes([0x00]))  # a boot-up nobody asked for
    monitor.logics["sonar_emcy"].feed(0.3, bytes([0x10, 0x81, 0x11, 0, 0, 0, 0, 0]))
    notices = monitor.notices()
    assert [(n.observer, n.at) for n in notices] == [("drive_heartbeat", 0.2), ("sonar_emcy", 0.3)]
    assert notices[0].what.startswith("unexpected boot-up") and "0x8110" in notices[1].what
    assert monitor.notices() == []  # taken


def test_the_channel_batches_are_half_the_tightest_channel_bound(robot) -> None:
    import dataclasses

    from candiag.agent.runner import MAX_CHANNEL_COALESCE_S, channel_coalesce

    assert channel_coalesce(robot) == pytest.approx(0.05)  # answers within 100 ms
    spec = robot.observers["motion_calls"]
    tight = dataclasses.replace(spec, params={**spec.params, "answer_within_ms": 20})
    tighter = dataclasses.replace(robot, observers={**robot.observers, "motion_calls": tight})
    assert channel_coalesce(tighter) == pytest.approx(0.01)
    frames_only = dataclasses.replace(robot, observers={
        oid: o for oid, o in robot.observers.items()
        if o.type.value not in ("periodic_event", "periodic_call", "conditional_event")})
    assert channel_coalesce(frames_only) == MAX_CHANNEL_COALESCE_S


def test_an_observer_reset_after_the_horizon_waits_for_it(robot) -> None:
    """After a repair the observers restart at R while a frame reader's
    horizon is still before R: nothing is judged before R, and no
    transition is dated before it."""
    monitor = Monitor(robot)
    monitor.reset(0.0)
    horizon = [0.0]
    monitor.set_horizons([(lambda: horizon[0], ["drive_emcy", "sync"])])
    monitor.reset(10.0)  # the repair's end
    monitor.logics["sync"].feed(9.99)  # routed after the reset, arrived before it
    horizon[0] = 9.9
    assert [c for c in monitor.tick(10.05) if c.observer in ("drive_emcy", "sync")] == []
    assert monitor.logics["drive_emcy"].state is ObserverState.UNKNOWN
    horizon[0] = 10.04
    changes = {c.observer: c for c in monitor.tick(10.06)}
    assert changes["drive_emcy"].state is ObserverState.OK
    assert changes["drive_emcy"].at >= 10.0
    assert changes["sync"].state is ObserverState.OK and changes["sync"].at >= 10.0


def test_a_busy_bus_shortens_the_sleep_between_batches(robot) -> None:
    """A fixed 100 ms sleep on a full 1 Mbit/s bus (~8,500 frames/s) would
    let 850 frames pile up, more than a socket's receive buffer holds: the
    sleep lets about half a batch gather at the rate the last one came."""
    from candiag.bus.source import MAX_BATCH

    monitor = Monitor(robot)
    router = routers_for(robot, monitor.logics)["can0"]
    source = FrameSource(robot, "can0", router, threading.Lock(), coalesce_s=0.1)
    assert source._sleep_for(10, 1.0) == 0.1  # no rate known yet
    assert source._sleep_for(19, 1.1) == 0.1  # 190 frames/s: the whole 100 ms
    sleep = source._sleep_for(850, 1.2)  # 8,500 frames/s
    assert sleep == pytest.approx((MAX_BATCH / 2) / 8500)
    assert sleep * 8500 <= MAX_BATCH / 2 + 1


def test_arrival_times_from_stamps_of_an_adapter_whose_clock_is_off() -> None:
    from candiag.bus.source import MAX_AGE_S, ArrivalClock

    kernel = ArrivalClock()  # stamps of the host's own clock: ages as they are
    assert kernel.arrival(100.0, 0.0) == 100.0
    assert kernel.arrival(100.1, 0.03) == pytest.approx(100.07)
    assert kernel.arrival(100.2, -0.001) == 100.2  # a hair in the future: now
    assert kernel.arrival(100.3, MAX_AGE_S + 0.1) == 100.3  # too old to trust: now
    assert kernel.arrival(100.4, 1e9) == 100.4  # not the wall clock at all
    ahead = ArrivalClock()  # an adapter 0.3 s behind the host: every age 0.3 s too much
    assert ahead.arrival(10.0, 0.3) == 10.0
    assert ahead.arrival(10.05, 0.33) == pytest.approx(10.02)
    behind = ArrivalClock()  # 0.4 s ahead of the host: negative ages
    assert behind.arrival(5.0, -0.4) == 5.0
    assert behind.arrival(5.05, -0.39) == pytest.approx(5.04)
    drifting = ArrivalClock()  # the offset grows 5 ms a second (a crystal drifts 0.05): followed
    t = got = 0.0
    for i in range(200):
        t = i * 0.05
        got = drifting.arrival(t, 0.3 + 0.005 * t)
    assert got == pytest.approx(t, abs=0.011)  # not 0.35 s early


def test_a_reader_that_fell_behind_and_caught_up_stalled(robot) -> None:
    monitor = Monitor(robot)
    monitor.reset(0.0)
    sync = monitor.logics["sync"]
    horizon = [0.0]
    monitor.set_horizons([(lambda: horizon[0], ["sync"])], names=["can0"])
    t = 0.0
    while t < 1.0:  # SYNC every 20 ms, read as it comes
        t = round(t + 0.02, 6)
        sync.feed(t)
        horizon[0] = t
        monitor.tick(t)
    assert sync.state is ObserverState.OK and monitor.stalls() == []
    while t < 2.5:  # the reader is not scheduled: its horizon stays at 1.0
        t = round(t + 0.1, 6)
        monitor.tick(t)
    assert sync.state is ObserverState.VIOLATED  # a hung reader does not hold its observers
    assert monitor.stalls() == []  # not over yet
    horizon[0] = t  # it runs again and delivers up to now
    monitor.tick(t)
    (stall,) = monitor.stalls()
    assert stall.source == "can0" and stall.since == 1.0 and stall.until == t
    assert sync.state is ObserverState.UNKNOWN and "sync" not in monitor.violated()
    assert monitor.last_change == t  # the settle time runs from the re-arming


def test_a_frame_batch_may_come_late_before_a_waiting_frame_looks_missing() -> None:
    """The agent's frame readers sleep FRAME_COALESCE_S between batches; the
    monitor holds their observers at their horizon for MAX_LAG_S at most:
    a batch may come 100 ms late before the observers are evaluated past
    frames still waiting in the socket (a SYNC, 60 ms apart, then missing)."""
    from candiag.agent.runner import FRAME_COALESCE_S
    from candiag.monitor import STALL_S

    assert MAX_LAG_S - FRAME_COALESCE_S >= 0.1 - 1e-9
    assert MAX_LAG_S < STALL_S  # a reader held back that long stalled: not a lag


def test_a_reader_that_keeps_up_never_stalls(robot) -> None:
    monitor = Monitor(robot)
    monitor.reset(0.0)
    horizon = [0.0]
    monitor.set_horizons([(lambda: horizon[0], ["sync"])], names=["can0"])
    for i in range(1, 100):  # batches 100 ms apart, the agent ticking at 20 Hz
        now = i * 0.05
        horizon[0] = now - now % 0.1
        monitor.tick(now)
    monitor.reset(10.0)  # a whole reset (a repair, the agent's stall) re-arms it
    horizon[0] = 5.0  # its horizon from before: the reset's time counts
    monitor.tick(10.3)
    monitor.tick(10.4)
    assert monitor.stalls() == []


def test_next_beat_is_the_first_beat_past_the_margin() -> None:
    from candiag.waker import next_beat

    assert next_beat(0.2, 0.0, now=10.05) == pytest.approx(10.2)
    assert next_beat(0.2, 0.006, now=10.05) == pytest.approx(10.206)
    assert next_beat(0.2, 0.006, now=10.206) == pytest.approx(10.406)  # woken on it: the next
    assert next_beat(0.2, 0.0, now=10.1995) == pytest.approx(10.4)  # within the margin: the next
    assert next_beat(0.2, 0.0, now=10.1995, at_least=0.0) == pytest.approx(10.2)


def test_on_a_beat_the_reader_reads_on_it_and_the_frames_keep_their_gaps(virtual) -> None:
    """beat_phase_s set: after the first batch the reader wakes on the beat
    of the monotonic clock (every 0.2 s, ``phase`` past it: half a batch
    from where a reader sleeping 0.2 s from its first read would read),
    and a batch read there keeps the gaps the frames came with."""
    make, sender, monitor, router = virtual
    routed: list[float] = []
    route = router.route

    def timed(at, msg):
        routed.append(time.monotonic())
        route(at, msg)

    router.route = timed
    phase = (time.monotonic() + 0.1) % 0.2
    make(coalesce_s=0.2, beat_phase_s=phase)
    end = time.monotonic() + 1.3
    while time.monotonic() < end:
        sender.send(_sync())
        time.sleep(0.013)
    batches = [t for prev, t in zip(routed, routed[1:]) if t - prev > 0.05]
    assert len(batches) >= 4, routed
    late = [round((t - phase) % 0.2, 4) for t in batches]
    assert all(x < 0.05 for x in late), late  # read on the beat (a wake-up may be late)
    assert monitor.logics["sync"].gap_min >= 0.008  # stamped as they came, not as read
