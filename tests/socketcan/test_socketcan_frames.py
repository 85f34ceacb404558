"""The agent's frame path over real SocketCAN: FrameSource (candiag.bus.source)
reading a vcan interface into a FrameRouter (candiag.observers.frames) and the
observers of a Monitor (candiag.monitor), on models/robot.yaml with its bus set
to socketcan.

- Kernel filters from the model: a model without a bus_state observer opens the
  bus with exactly the watched ids as kernel filters (read back from the socket);
  an unwatched id never reaches the router. With the bus_state observer the
  socket takes every frame and the unwatched id is counted as such.
- Error frames (sent with CAN_ERR_FLAG, which vcan delivers to every raw socket
  by its error mask) are counted by the router, by class by the bus_state
  observer, and drive it to error-passive and bus-off.
- The interface going down (``ip link set down`` on a scratch vcan interface):
  the source reports it, the bus_state observer is violated "interface down";
  after ``ip link set up`` frames are counted again and the observer is ok.
- restart_bus (candiag.bus.restart) on that interface: the real ``ip`` down and
  up, the Bus reopened under the live source, monitoring resumed.

Frames the tests need flowing are sent by the kernel's broadcast manager
(python-can ``send_periodic`` on socketcan is a CAN_BCM socket): a producer
whose period does not depend on the guest's slow Python. The robot's
observer windows are scaled by CANDIAG_TIME_SCALE (tests/socketcan/conftest.py)
so that a slow guest cannot make the bus look silent.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from typing import Callable, Iterator

import can
import pytest

from candiag.bus.restart import restart_bus
from candiag.bus.source import FrameSource, kernel_filters
from candiag.model.types import Model, ObserverState
from candiag.monitor import Monitor
from candiag.observers.busstate import BusState
from candiag.observers.frames import FrameRouter

pytestmark = pytest.mark.socketcan

SOL_CAN_RAW, CAN_RAW_FILTER = 101, 1
CAN_EFF_FLAG, CAN_ERR_FLAG = 0x80000000, 0x20000000
CAN_ERR_CRTL, CAN_ERR_PROT, CAN_ERR_BUSOFF, CAN_ERR_BUSERROR = 0x004, 0x008, 0x040, 0x080
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_ACTIVE = 0x10, 0x40
OK, VIOLATED = ObserverState.OK, ObserverState.VIOLATED

SYNC = 0x080
UNWATCHED = 0x123  # no connection of the robot uses it
#: Every id an observer of the robot model watches on can0 (all 11-bit): SYNC,
#: the EMCY, TPDO1 and heartbeat of the drive and the sonar. (The drive's RPDO1,
#: 0x202, is a connection with no observer: not watched.)
WATCHED = [0x080, 0x082, 0x083, 0x182, 0x183, 0x702, 0x703]


class Watched:
    """One model bus read live: a Monitor's observers, the FrameRouter of can0 over
    them and a FrameSource on the model's socketcan channel (the agent's wiring,
    candiag/agent/runner.py, without the agent)."""

    def __init__(self, model: Model, scale: float = 1) -> None:
        self.model = model
        self.lock = threading.Lock()
        self.monitor = Monitor(model)
        self.router = FrameRouter(model, "can0", self.monitor.logics)
        self.reports: list[tuple[str, dict]] = []
        self.source = FrameSource(model, "can0", self.router, self.lock,
                                  on_report=lambda verb, fields: self.reports.append((verb, fields)))
        for logic in self.router.bus_observers:
            # The error-rate and error-passive window is a constant of the observer's,
            # not a model parameter: scaled here with the model's windows.
            logic.WINDOW_S = BusState.WINDOW_S * scale
        with self.lock:
            self.monitor.reset(time.monotonic())
        self.source.start()

    def close(self) -> None:
        self.source.stop()

    @property
    def bus_state(self) -> BusState:
        logic = self.monitor.logics["can0_state"]
        assert isinstance(logic, BusState)
        return logic

    def observed(self, oid: str = "can0_state") -> tuple[ObserverState, str]:
        """Tick the monitor now; the observer's state and detail."""
        with self.lock:
            self.monitor.tick(time.monotonic())
            logic = self.monitor.logics[oid]
            return logic.state, logic.detail

    def frames(self) -> int:
        with self.lock:
            return self.router.stats.frames

    def verbs(self) -> list[str]:
        return [verb for verb, _ in self.reports]


@pytest.fixture
def watch(timeout) -> Iterator[Callable[..., Watched]]:
    """``watch(model, scaled=False)``; with ``scaled`` the bus-state observer's own
    one-second window is stretched by the tier's time scale too."""
    made: list[Watched] = []

    def make(model: Model, scaled: bool = False) -> Watched:
        made.append(Watched(model, timeout(1) if scaled else 1))
        return made[-1]

    yield make
    for w in made:
        w.close()


def _kernel_filters(bus: can.BusABC) -> list[tuple[int, int]]:
    raw = bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, 8 * 64)
    return sorted(struct.unpack_from("=II", raw, i) for i in range(0, len(raw), 8))


def _open(source: FrameSource, eventually) -> can.BusABC:
    eventually(lambda: source.bus is not None, 2, "the frame source did not open its bus")
    assert source.bus is not None
    return source.bus


def _error(can_id: int, data1: int = 0, data2: int = 0) -> can.Message:
    return can.Message(arbitration_id=can_id, is_error_frame=True, is_extended_id=False,
                       data=bytes([0, data1, data2, 0, 0, 0, 0, 0]))


def _sync() -> can.Message:
    return can.Message(arbitration_id=SYNC, is_extended_id=False, data=b"")


@pytest.fixture
def periodic_sync(make_bus) -> Iterator[Callable[[str], None]]:
    """``periodic_sync(channel)``: SYNC every 20 ms from the kernel's broadcast manager."""
    tasks: list[can.broadcastmanager.CyclicSendTaskABC] = []

    def start(channel: str) -> None:
        bus = make_bus(channel)
        task = bus.send_periodic(_sync(), 0.020)
        tasks.append(task)

    yield start
    for task in tasks:
        task.stop()


# -- kernel filters -------------------------------------------------------------------------


def test_a_model_without_bus_state_opens_the_bus_with_kernel_filters(
        robot_on, watch, make_bus, channel, eventually):
    model = robot_on(channel, without=("can0_state",))
    w = watch(model)
    assert w.router.bus_observers == []
    assert [cob_id for cob_id, ext in w.router.watched_ids] == WATCHED
    assert kernel_filters(model, w.router) == [
        {"can_id": cob_id, "can_mask": 0x7FF, "extended": False} for cob_id in WATCHED]
    bus = _open(w.source, eventually)
    # In the kernel: one filter per watched id, 11-bit only (EFF in the mask).
    assert _kernel_filters(bus) == [(cob_id, CAN_EFF_FLAG | 0x7FF) for cob_id in WATCHED]

    tx = make_bus()
    tx.send(can.Message(arbitration_id=UNWATCHED, is_extended_id=False, data=b"x"))
    tx.send(can.Message(arbitration_id=SYNC, is_extended_id=True, data=b""))  # 29-bit 0x080
    tx.send(_sync())  # the fence: once it is counted, the others would have been too
    eventually(lambda: w.frames() >= 1, 2, "SYNC never reached the router")
    stats = w.router.stats
    assert (stats.frames, stats.unwatched, sorted(stats.per_id)) == (1, 0, [SYNC])


def test_a_model_with_bus_state_takes_every_frame(robot_on, watch, make_bus, channel, eventually):
    model = robot_on(channel)
    w = watch(model)
    assert len(w.router.bus_observers) == 1
    assert kernel_filters(model, w.router) is None  # silence and load need every frame
    bus = _open(w.source, eventually)
    assert _kernel_filters(bus) == [(0, 0)]  # python-can's "pass everything"

    tx = make_bus()
    tx.send(can.Message(arbitration_id=UNWATCHED, is_extended_id=False, data=b"x"))
    tx.send(_sync())
    eventually(lambda: w.frames() >= 2, 2, lambda: f"{w.frames()} frames counted, not 2")
    stats = w.router.stats
    assert (stats.frames, stats.unwatched, sorted(stats.per_id)) == (2, 1, [SYNC, UNWATCHED])


# -- error frames ---------------------------------------------------------------------------


def test_error_frames_are_counted_by_class_and_drive_the_bus_state(
        robot_on, watch, make_bus, channel, eventually, timeout):
    w = watch(robot_on(channel, scale=timeout(1)), scaled=True)
    _open(w.source, eventually)
    tx = make_bus()
    tx.send(_sync())
    eventually(lambda: w.observed()[0] is OK, 2, lambda: f"bus state {w.observed()}")

    # The controller went error-passive (python-can's is_error_frame) ...
    tx.send(_error(CAN_ERR_CRTL, data1=CAN_ERR_CRTL_RX_PASSIVE))
    # ... and a bus error with a protocol violation, from a raw socket as C would send it.
    raw = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        raw.bind((channel,))
        raw.send(struct.pack("=IB3x8s", CAN_ERR_FLAG | CAN_ERR_PROT | CAN_ERR_BUSERROR, 8,
                             bytes([0, 0, 0x08, 0, 0, 0, 0, 0])))
    finally:
        raw.close()
    eventually(lambda: w.bus_state.error_frames == 2, 2,
               lambda: f"{w.bus_state.error_frames} error frames seen, not 2")
    assert w.router.stats.error_frames == 2
    assert w.router.stats.frames == 1  # error frames are not counted as frames
    assert w.bus_state.by_class == {"controller": 1, "protocol": 1, "bus_error": 1}
    assert w.observed() == (VIOLATED, "error-passive")

    # Bus-off wins over error-passive; the next data frame means it recovered.
    tx.send(_error(CAN_ERR_BUSOFF))
    eventually(lambda: w.observed()[1] == "bus-off", 2, lambda: f"bus state {w.observed()}")
    tx.send(_sync())
    eventually(lambda: w.bus_state.bus_off_at is None, 2, "a frame after bus-off did not clear it")
    assert w.observed() == (VIOLATED, "error-passive")
    # Back to error-active: ok again.
    tx.send(_error(CAN_ERR_CRTL, data1=CAN_ERR_CRTL_ACTIVE))
    tx.send(_sync())
    eventually(lambda: w.observed()[0] is OK, 2, lambda: f"bus state {w.observed()}")
    assert w.bus_state.by_class == {"controller": 2, "protocol": 1, "bus_error": 1, "bus_off": 1}
    assert w.router.stats.error_frames == 4


def test_error_frames_pass_the_kernel_filters_of_the_source(
        robot_on, watch, make_bus, channel, eventually):
    w = watch(robot_on(channel, without=("can0_state",)))
    _open(w.source, eventually)
    tx = make_bus()
    tx.send(_error(CAN_ERR_CRTL, data1=CAN_ERR_CRTL_RX_PASSIVE))
    tx.send(_sync())
    eventually(lambda: w.frames() >= 1, 2, "SYNC never reached the router")
    assert w.router.stats.error_frames == 1  # counted, with no bus_state observer to feed


# -- the interface going down and coming back -----------------------------------------------


def test_interface_down_is_reported_and_monitoring_resumes_when_it_is_up(
        robot_on, watch, scratch_iface, ip, periodic_sync, eventually, timeout):
    w = watch(robot_on(scratch_iface, scale=timeout(1)), scaled=True)
    _open(w.source, eventually)
    periodic_sync(scratch_iface)
    eventually(lambda: w.observed()[0] is OK and w.observed("sync")[0] is OK, 3,
               lambda: f"bus state {w.observed()}, sync {w.observed('sync')}")

    down = ip("link", "set", scratch_iface, "down")
    assert down.returncode == 0, down.stderr
    eventually(lambda: "interface down" in w.verbs(), 3,
               lambda: f"the source did not report the interface down: {w.verbs()}")
    assert w.source.down
    assert w.observed() == (VIOLATED, "interface down")
    assert w.source.bus is not None, "the Bus stays open while the interface is down"
    counted = w.frames()

    up = ip("link", "set", scratch_iface, "up")
    assert up.returncode == 0, up.stderr
    # (source.down is cleared before the report is made: wait for the report.)
    eventually(lambda: "interface up" in w.verbs(), 3,
               lambda: f"the source did not report the interface up: {w.verbs()}")
    assert not w.source.down
    eventually(lambda: w.frames() >= counted + 3, 3,
               lambda: f"frames counted {w.frames()}, not more than {counted} after up")
    eventually(lambda: w.observed()[0] is OK, 3, lambda: f"bus state {w.observed()}")
    assert w.source.reopens == 0 and w.source.restarts == 0  # the same Bus went on


def test_restart_bus_sets_the_interface_down_and_up_and_reopens(
        robot_on, watch, scratch_iface, ip, periodic_sync, eventually, timeout):
    model = robot_on(scratch_iface, scale=timeout(1))
    w = watch(model, scaled=True)
    old = _open(w.source, eventually)
    periodic_sync(scratch_iface)
    eventually(lambda: w.observed()[0] is OK, 3, lambda: f"bus state {w.observed()}")
    counted = w.frames()

    report = restart_bus(model.components["can0"], w.source,
                         reopen_timeout_s=timeout(2.0), command_timeout_s=timeout(5.0))
    assert report.ok, report.to_json()
    assert [(s.name, s.argv) for s in report.steps] == [
        ("link down", ("ip", "link", "set", scratch_iface, "down")),
        ("link up", ("ip", "link", "set", scratch_iface, "up")),
        ("reopen", None)]
    assert (report.interface, report.channel) == ("socketcan", scratch_iface)
    assert w.source.bus is not None and w.source.bus is not old  # a new Bus

    # Recovery: frames flow into the same router again and the bus state is ok.
    eventually(lambda: w.frames() >= counted + 3, 3,
               lambda: f"frames counted {w.frames()}, not more than {counted} after the restart")
    eventually(lambda: w.observed()[0] is OK and not w.source.down, 3,
               lambda: f"bus state {w.observed()}, source down={w.source.down}")
    link = ip("-json", "link", "show", "dev", scratch_iface)
    assert '"UP"' in link.stdout, link.stdout
