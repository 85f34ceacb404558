"""Bus-level diagnosis through the core, live, on the robot model
(models/robot.yaml): the emulated drive and sonar on a python-can
``virtual`` bus, a SYNC producer thread standing in for the CAN service
(20 ms period, and the NMT start of the nodes), the agent's FrameSource
reading the bus into the bus-level observers, a Monitor ticked every 10 ms
and the Kernel on its first stable snapshot. Software observers are not fed
(they stay unknown, out of the snapshot). Real time; each scenario is short.
"""

from __future__ import annotations

import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import can
import can.interfaces.virtual
import pytest

from candiag.bus.source import FrameSource
from candiag.diagnosis import Kernel
from candiag.emulate import EmulatedNetwork, NodeSpec, run_nodes
from candiag.model.types import Model, ObserverState, ObserverType
from candiag.monitor import Monitor
from candiag.observers import build_observer
from candiag.observers.frames import routers_for
from candiag.repair import plan_repair

MODELS = Path(__file__).resolve().parent.parent / "models"
BUS_LEVEL = frozenset({ObserverType.PERIODIC_FRAME, ObserverType.CONDITIONAL_FRAME,
                       ObserverType.HEARTBEAT, ObserverType.EMCY, ObserverType.BUS_STATE,
                       ObserverType.FOREIGN_FRAMES})
SYNC_PERIOD_S = 0.020
TICK_S = 0.010
HEALTHY_WITHIN_S = 1.0
DIAGNOSED_WITHIN_S = 1.5


class SyncProducer:
    """The CAN service's part of the bus: NMT start (all nodes) once, then
    SYNC every 20 ms from a Bus of its own."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-sync", daemon=True)

    def start(self) -> None:
        self.bus.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
        self._thread.start()

    def _run(self) -> None:
        sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
        next_at = time.monotonic()
        self.sent: list[tuple[float, float]] = []  # (when due, how late it went)
        while not self._stop.is_set():
            self.bus.send(sync)
            now = time.monotonic()
            self.sent.append((next_at, now - next_at))
            next_at += SYNC_PERIOD_S
            self._stop.wait(max(0.0, next_at - now))

    def late_share(self, since: float, by_s: float = 0.001) -> float:
        """The share of SYNCs due since ``since`` that went ``by_s`` or more late."""
        sent = [late for due, late in self.sent if due >= since]
        return sum(late >= by_s for late in sent) / max(1, len(sent))

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()


@dataclass
class Outcome:
    diagnosis: tuple[str, ...]
    violated: list[str]
    states: dict[str, ObserverState]
    after_s: float  # from the fault to the diagnosis
    ranked: list[tuple[str, ...]] = field(default_factory=list)
    modes: tuple[str, ...] = ()  # of the top-ranked diagnosis


class Robot:
    """The robot's bus, live."""

    def __init__(self, model: Model, unfed: frozenset[str] = frozenset()) -> None:
        self.model = model
        self.channel = f"diag-{uuid.uuid4().hex}"
        nodes = [c for c in model.components.values() if c.params.get("emulate")]
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel)
        self.emu: EmulatedNetwork = run_nodes(
            [NodeSpec(c.id, int(c.params["node_id"]), str(c.params["eds"]),
                      int(c.params["heartbeat_ms"]), c.id) for c in nodes], self.emu_bus)
        self.sync = SyncProducer(self.channel)
        self.sync.start()
        self.logics = {oid: build_observer(spec) for oid, spec in model.observers.items()
                       if spec.type in BUS_LEVEL and oid not in unfed}
        windows = [model.observers[oid].window_ms for oid in self.logics]
        self.monitor = Monitor(model, max(windows) * 1.25 / 1e3, self.logics)
        self.kernel = Kernel(model)
        self.lock = threading.Lock()
        router = routers_for(model, self.logics)["can0"]
        self.source = FrameSource(model, "can0", router, self.lock,
                                  factory=lambda **kw: can.Bus(**{**kw, "channel": self.channel}))
        self.source.start()
        with self.lock:
            self.monitor.reset(time.monotonic())

    def close(self) -> None:
        self.source.stop()
        self.sync.close()
        self.emu.stop()
        self.emu_bus.shutdown()

    def _tick(self) -> float:
        now = time.monotonic()
        with self.lock:
            self.monitor.tick(now)
        return now

    def healthy(self) -> None:
        """Tick until every bus-level observer is ok."""
        deadline = time.monotonic() + HEALTHY_WITHIN_S
        while time.monotonic() < deadline:
            self._tick()
            if self.monitor.all_ok():
                return
            time.sleep(TICK_S)
        states = {o: s.value for o, s in self.monitor.states().items() if s is not ObserverState.OK}
        raise AssertionError(f"not healthy after {HEALTHY_WITHIN_S} s: {states}")

    def diagnose_after(self, fault: Callable[[], None], within_s: float = DIAGNOSED_WITHIN_S) -> Outcome:
        """Inject ``fault``, tick until the snapshot is stable with a
        violation (or ``within_s`` passes), diagnose it."""
        t0 = time.monotonic()
        fault()
        while True:
            now = self._tick()
            if self.monitor.violated() and self.monitor.stable(now):
                break
            if now - t0 > within_s:
                break
            time.sleep(TICK_S)
        with self.lock:
            states = {oid: logic.state for oid, logic in self.logics.items()
                      if logic.state is not ObserverState.UNKNOWN}
            violated = self.monitor.violated()
        result = self.kernel.diagnose(states)
        first = result.first()
        top = first.components if result.conflicts else ()
        ranked = [d.components for d in result.diagnoses(5)] if result.conflicts else []
        return Outcome(top, violated, states, now - t0, ranked, first.modes if top else ())


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    before = set(threading.enumerate())
    channels_before = set(can.interfaces.virtual.channels)
    yield
    deadline = time.monotonic() + 2.0
    while set(threading.enumerate()) - before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not set(threading.enumerate()) - before, f"leaked: {set(threading.enumerate()) - before}"
    assert set(can.interfaces.virtual.channels) <= channels_before, "leaked a virtual channel"


@pytest.fixture
def live(robot: Model) -> Iterator[Robot]:
    # The SYNC producer, the nodes and the agent's reader are threads of one
    # process here, not devices of their own: a thread waiting for the GIL
    # must not make the producer's cadence jitter by Python's 5 ms switch
    # interval (the foreign-frames twin judges that cadence).
    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    r = Robot(robot)
    try:
        r.healthy()
        yield r
    finally:
        r.close()
        sys.setswitchinterval(interval)


def every_sender_stops(live: Robot) -> Callable[[], None]:
    def fault() -> None:
        live.sync.stop()
        for node in live.emu:
            node.faults.silence()
    return fault


def test_healthy_bus_diagnoses_nothing(live: Robot) -> None:
    outcome = live.diagnose_after(lambda: None, within_s=0.5)
    assert outcome.violated == []
    assert outcome.diagnosis == ()


def test_silent_drive(live: Robot) -> None:
    outcome = live.diagnose_after(live.emu["drive"].faults.silence)
    assert outcome.diagnosis == ("drive",), outcome
    assert outcome.violated == ["drive_heartbeat", "drive_tpdo1", "drive_tpdo1_rate"]
    assert outcome.states["sonar_heartbeat"] is ObserverState.OK  # the bus carries frames


def test_dead_bus(live: Robot) -> None:
    outcome = live.diagnose_after(every_sender_stops(live))
    assert outcome.diagnosis == ("can0",), outcome
    # with SYNC gone, the conditional observer of drive.tpdo1 has nothing to judge
    assert outcome.states.get("drive_tpdo1") is not ObserverState.OK


def test_babbling_drive(live: Robot) -> None:
    outcome = live.diagnose_after(lambda: live.emu["drive"].faults.babble(0x182), within_s=1.0)
    assert outcome.diagnosis == ("drive",), outcome
    # the rate bound sees it; the conditional observer (answered in time) does not
    assert "drive_tpdo1_rate" in outcome.violated


class Flood:
    """A transmitter the model does not name: ``per_s`` frames a second of
    ``can_id`` from a Bus of its own, in bursts every 10 ms."""

    def __init__(self, channel: str, can_id: int, per_s: int, data: bytes = b"") -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        self.burst = max(1, per_s // 100)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-flood", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            for _ in range(self.burst):
                self.bus.send(self.msg)
            next_at += 0.01
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self.bus.shutdown()


def test_a_foreign_sync_flood_ranks_the_foreign_transmitter_next(live: Robot) -> None:
    flood = Flood(live.channel, 0x080, 2000)
    try:
        outcome = live.diagnose_after(flood.start)
    finally:
        flood.close()
    assert "sync" in outcome.violated
    # the CAN service (SYNC's producer) first; after its restart did not
    # help, the agent takes the next: a transmitter the model does not name
    assert outcome.ranked[:2] == [("CAN",), ("can0.foreign",)], outcome


@pytest.mark.parametrize("can_id, data, observer", [(0x080, b"", "sync"),
                                                     (0x182, bytes(8), "drive_tpdo1_rate")])
def test_another_transmitter_beside_an_intact_cadence_is_the_foreign_one_first(
        live: Robot, can_id: int, data: bytes, observer: str) -> None:
    """100 frames/s on a model id from a node the model does not know,
    while the id's producer goes on at its period (issue 11): its twin
    sees frames beside the producer's cadence, and the one diagnosis is
    the foreign transmitter; the producer is not blamed."""
    for attempt in range(3):
        flood = Flood(live.channel, can_id, 100, data)
        start = time.monotonic()
        try:
            outcome = live.diagnose_after(flood.start)
            detail = live.logics[f"{observer}.foreign"].status(time.monotonic())["detail"]
        finally:
            flood.close()
        late = live.sync.late_share(start)
        if f"{observer}.foreign" in outcome.violated or "cadence is broken" not in detail:
            break
        # The producer (a thread here, beside the nodes and the reader, or
        # the drive answering its SYNC) kept no cadence on this loaded
        # machine, as the twin saw: the scenario's premise did not hold, and
        # a broken cadence is rightly no evidence (tests/test_cadence.py
        # judges the same frames without a machine's load). Again, after
        # the twin has seen the flood end.
        time.sleep(1.5)
        live.healthy()
    assert f"{observer}.foreign" in outcome.violated, (detail, f"{late:.0%} of SYNCs late", outcome)
    assert outcome.diagnosis == ("can0.foreign",), outcome


def test_frames_on_a_pdo_id_while_its_node_is_pre_operational_are_anothers(live: Robot) -> None:
    """A dense flood on the drive's TPDO1 id (no cadence can be told in it)
    while the drive is pre-operational, as after the agent's reset of it:
    its heartbeats say it sends no PDO, so the frames are another's."""
    drive = int(live.model.components["drive"].params["node_id"])
    flood = Flood(live.channel, 0x182, 2000, bytes(8))

    def fault() -> None:
        live.sync.bus.send(can.Message(arbitration_id=0x000, data=bytes([0x80, drive]), is_extended_id=False))
        flood.start()

    try:
        outcome = live.diagnose_after(fault, within_s=3.0)
        twin = live.logics["drive_tpdo1_rate.foreign"]
        detail = twin.status(time.monotonic())["detail"]
    finally:
        flood.close()
    assert "drive_tpdo1_rate.foreign" in outcome.violated, (detail, outcome)
    assert "while drive was pre_operational" in detail
    assert "can0.foreign" in outcome.diagnosis, outcome


def test_a_flood_of_unknown_ids_is_a_bus_load_violation_and_no_repair(live: Robot) -> None:
    flood = Flood(live.channel, 0x123, 4500, bytes(8))  # 123-bit frames: 111 % of 500 kbit/s
    try:
        outcome = live.diagnose_after(flood.start, within_s=3.0)
        detail = live.logics["can0_state"].detail
    finally:
        flood.close()
    assert "can0_state" in outcome.violated, outcome
    assert detail.startswith("bus load "), detail
    # frames still pass: the bus is degraded, not dead, and that is
    # reported, not restarted
    assert outcome.diagnosis == ("can0",) and outcome.modes == ("degraded",), outcome
    plan = plan_repair(live.model, outcome.diagnosis, dict(zip(outcome.diagnosis, outcome.modes)))
    assert plan.report == ("can0",) and not plan.steps, plan
