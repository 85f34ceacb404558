"""The live frame source never dies and never busy-loops because of the bus:
interface down (ENETDOWN), adapter gone (ENODEV), a bus that raises, a reader
thread that dies; an error-frame storm and a flood are counted."""

from __future__ import annotations

import errno
import threading
import time
import uuid

import can
import pytest

from candiag.bus.source import FrameSource, bus_kwargs, kernel_filters
from candiag.model.types import ObserverState
from candiag.monitor import Monitor
from candiag.observers.frames import routers_for


def wait_until(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class ScriptedBus(can.BusABC):
    """A bus whose recv() plays a script: messages, exceptions, or None."""

    def __init__(self, script, **kwargs):
        self.script = script
        self.calls = 0
        self.closed = False
        super().__init__(channel="scripted")

    def _recv_internal(self, timeout):
        self.calls += 1
        if self.script:
            item = self.script.pop(0)
            if isinstance(item, BaseException):
                raise item
            return item, False
        time.sleep(min(timeout or 0.01, 0.01))
        return None, False

    def send(self, msg, timeout=None):
        pass

    def shutdown(self):
        self.closed = True
        super().shutdown()


def enetdown():
    return can.CanOperationError("Network is down", error_code=errno.ENETDOWN)


def enodev():
    return can.CanOperationError("No such device", error_code=errno.ENODEV)


def hb(node_id=2, state=0x05):
    return can.Message(arbitration_id=0x700 + node_id, data=bytes([state]), is_extended_id=False)


@pytest.fixture
def parts(robot):
    monitor = Monitor(robot)
    router = routers_for(robot, monitor.logics)["can0"]
    monitor.reset(time.monotonic())
    return robot, monitor, router, threading.Lock()


def test_interface_down_is_reported_and_monitoring_resumes(parts):
    model, monitor, router, lock = parts
    buses = []
    reports = []

    def factory(**kwargs):
        bus = ScriptedBus([hb(), enetdown(), None, None, hb(), hb()])
        buses.append(bus)
        return bus

    source = FrameSource(model, "can0", router, lock, factory=factory,
                         on_report=lambda verb, fields: reports.append(verb))
    source.DOWN_POLL_S = 0.01
    source.start()
    try:
        assert wait_until(lambda: router.stats.frames >= 3)
        assert "interface down" in reports and reports.index("interface down") < reports.index("interface up")
        assert len(buses) == 1  # the socket stays: no reopen for a downed interface
        bus_state = monitor.logics["can0_state"]
        assert bus_state.down_since is None
    finally:
        source.stop()
    assert buses[0].closed


def test_interface_down_violates_the_bus_state_observer(parts):
    model, monitor, router, lock = parts
    source = FrameSource(model, "can0", router, lock,
                         factory=lambda **kw: ScriptedBus([hb(), enetdown()]))
    source.start()
    try:
        assert wait_until(lambda: source.down)
        with lock:
            monitor.tick(time.monotonic())
        assert monitor.logics["can0_state"].state is ObserverState.VIOLATED
        assert monitor.logics["can0_state"].detail == "interface down"
    finally:
        source.stop()


def test_adapter_gone_closes_and_reopens_with_backoff(parts):
    model, monitor, router, lock = parts
    buses = []
    opened_at = []

    def factory(**kwargs):
        opened_at.append(time.monotonic())
        script = [enodev()] if len(buses) < 3 else [hb(), hb()]
        bus = ScriptedBus(script)
        buses.append(bus)
        return bus

    source = FrameSource(model, "can0", router, lock, factory=factory)
    source.BACKOFF_MIN_S = 0.02
    source.start()
    try:
        assert wait_until(lambda: router.stats.frames >= 2)
    finally:
        source.stop()
    assert len(buses) == 4 and all(b.closed for b in buses)
    gaps = [b - a for a, b in zip(opened_at, opened_at[1:])]
    assert gaps[1] > gaps[0] * 1.5  # exponential backoff, no busy loop
    assert source.reopens == 3


def test_a_bus_that_cannot_be_opened_is_retried_not_fatal(parts):
    model, monitor, router, lock = parts
    attempts = []

    def factory(**kwargs):
        attempts.append(1)
        if len(attempts) < 3:
            raise can.CanInterfaceNotImplementedError("no such interface")
        return ScriptedBus([hb()])

    source = FrameSource(model, "can0", router, lock, factory=factory)
    source.BACKOFF_MIN_S = 0.01
    source.start()
    try:
        assert wait_until(lambda: router.stats.frames == 1)
        assert source.errors == 2
    finally:
        source.stop()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_reader_thread_is_noticed_and_restarted(parts):
    model, monitor, router, lock = parts
    reports = []
    scripts = [[RuntimeError("a bug in a backend")], [hb()]]  # the first reader dies of it
    source = FrameSource(model, "can0", router, lock,
                         factory=lambda **kw: ScriptedBus(scripts.pop(0) if scripts else []),
                         on_report=lambda verb, fields: reports.append(verb))
    source.start()
    try:
        assert wait_until(lambda: not source._thread.is_alive())
        source._close()
        assert source.check() is False and reports[-1] == "reader restarted"
        assert wait_until(lambda: router.stats.frames == 1)  # the new reader reads again
        assert source.check() is True and source.restarts == 1
    finally:
        source.stop()


def test_error_frame_storm_and_flood_on_a_virtual_bus(parts):
    model, monitor, router, lock = parts
    channel = f"storm-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)

    def factory(**kwargs):
        kwargs["channel"] = channel
        return can.Bus(**kwargs)

    source = FrameSource(model, "can0", router, lock, factory=factory)
    source.start()
    try:
        time.sleep(0.1)
        for _ in range(2000):  # error frames: no ACK
            tx.send(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8)))
        for i in range(20000):  # a flood, unwatched ids and malformed ones among them
            tx.send(can.Message(arbitration_id=0x100 + (i % 50), data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x702, data=b"", is_extended_id=False))  # no data
        tx.send(can.Message(arbitration_id=0x18FF0001, data=b"\x01", is_extended_id=True))
        assert wait_until(lambda: router.stats.frames >= 20002 and router.stats.error_frames == 2000)
        with lock:
            monitor.tick(time.monotonic())
        bus_state = monitor.logics["can0_state"]
        assert bus_state.by_class == {"no_ack": 2000}
        assert bus_state.state is ObserverState.VIOLATED  # 2000 error frames/s > 20
        assert monitor.logics["drive_heartbeat"].malformed == 1
        assert router.stats.unwatched >= 20001
    finally:
        source.stop()
        tx.shutdown()


def test_kernel_filters_only_without_a_bus_state_observer(robot):
    from dataclasses import replace
    from types import MappingProxyType

    monitor = Monitor(robot)
    router = routers_for(robot, monitor.logics)["can0"]
    assert kernel_filters(robot, router) is None  # can0_state needs every frame
    observers = {k: v for k, v in robot.observers.items() if k != "can0_state"}
    lean = replace(robot, observers=MappingProxyType(observers))
    monitor = Monitor(lean)
    router = routers_for(lean, monitor.logics)["can0"]
    filters = kernel_filters(lean, router)
    assert {"can_id": 0x702, "can_mask": 0x7FF, "extended": False} in filters
    assert {"can_id": 0x080, "can_mask": 0x7FF, "extended": False} in filters
    assert bus_kwargs(robot.components["can0"]) == {"interface": "virtual", "channel": "robot",
                                                     "receive_own_messages": False}
