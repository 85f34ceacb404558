"""Emulated CANopen nodes (candiag.emulate).

Two tiers: the pure parts (NMT parsing, PDO packing, timers, a node on a
recording port with a fake clock: no threads, no sleeps), then the nodes on
python-can's ``virtual`` bus against a real canopen master (Network +
RemoteNode with the same EDS on a second Bus on the same channel).
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Iterator

import can
import can.interfaces.virtual
import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from candiag.emulate import (
    EmulatedNetwork, EmulatedNode, NMTCommand, NodeSpec, run_nodes,
)
from candiag.emulate import nmt, pdo
from candiag.emulate.timers import Timers
from candiag.errors import AdapterError
from candiag.model.types import NMTState

ROOT = Path(__file__).resolve().parent.parent
DRIVE_EDS = ROOT / "models" / "eds" / "drive.eds"
SONAR_EDS = ROOT / "models" / "eds" / "sonar.eds"
DRIVE, SONAR = 2, 3
HB_MS = 20  # short heartbeats keep the file fast


# --------------------------------------------------------------------------
# pure tier
# --------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class RecordingPort:
    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, cob_id: int, data: bytes) -> None:
        self.sent.append((cob_id, data))

    def of(self, cob_id: int) -> list[bytes]:
        return [d for c, d in self.sent if c == cob_id]


def test_parse_nmt_command_addressed_broadcast_and_foreign() -> None:
    assert nmt.parse_command(b"\x01\x02", 2) is NMTCommand.START
    assert nmt.parse_command(b"\x81\x00", 2) is NMTCommand.RESET_NODE
    assert nmt.parse_command(b"\x01\x03", 2) is None  # another node
    assert nmt.parse_command(b"\x05\x02", 2) is None  # unknown specifier
    assert nmt.parse_command(b"\x01", 2) is None  # wrong length
    assert not nmt.allowed(NMTState.STOPPED, nmt.Service.SDO)
    assert nmt.allowed(NMTState.STOPPED, nmt.Service.HEARTBEAT)
    assert not nmt.allowed(NMTState.PRE_OPERATIONAL, nmt.Service.PDO)


def test_pdo_pack_and_unpack_bit_fields() -> None:
    config = pdo.PdoConfig(
        number=1, cob_id=0x181, valid=True, transmission_type=1, inhibit_100us=0,
        event_timer_ms=0,
        mapping=(
            pdo.MappedObject(0x2000, 1, 4),
            pdo.MappedObject(0x0005, 0, 4),  # dummy
            pdo.MappedObject(0x2000, 2, 16),
        ),
    )
    values = {(0x2000, 1): b"\x0b", (0x2000, 2): b"\x34\x12"}
    data = pdo.pack(config, lambda i, s: values[(i, s)])
    assert data == b"\x0b\x34\x12"
    assert pdo.unpack(config, data) == [
        (pdo.MappedObject(0x2000, 1, 4), 0x0B),
        (pdo.MappedObject(0x2000, 2, 16), 0x1234),
    ]


def test_timers_with_fake_clock() -> None:
    clock = FakeClock()
    timers = Timers(clock)
    fired: list[str] = []
    timers.every("hb", 0.25, lambda: fired.append("hb"))  # binary fractions: exact sums
    timers.every("flood", 1 / 64, lambda: fired.append("f"), first_in_s=0.0, catch_up=True)
    clock.now += 0.25
    next_due = timers.run_due(clock.now)
    assert fired.count("hb") == 1
    assert fired.count("f") == 17  # made up the missed runs (0, 1/64, ... 16/64)
    assert next_due == clock.now + 1 / 64
    clock.now += 1.0  # a long stall: the heartbeat runs once, not four times
    fired.clear()
    timers.run_due(clock.now)
    assert fired.count("hb") == 1
    timers.cancel("flood")
    assert timers.keys() == ["hb"]


def test_node_boot_heartbeat_and_nmt_without_a_bus() -> None:
    clock, port = FakeClock(), RecordingPort()
    node = EmulatedNode("drive", DRIVE, DRIVE_EDS, port, heartbeat_ms=50, clock=clock)
    node.power_on()
    assert port.sent == [(0x702, b"\x00")]
    assert node.state is NMTState.PRE_OPERATIONAL
    for _ in range(3):
        clock.now += 0.05
        node.timers.run_due(clock.now)
    assert port.of(0x702)[1:] == [b"\x7f"] * 3
    node.on_frame(0x000, nmt.command_frame(NMTCommand.START, 0))
    clock.now += 0.05
    node.timers.run_due(clock.now)
    assert port.of(0x702)[-1] == b"\x05"
    node.on_frame(0x080, b"")
    assert port.of(0x182) == [bytes(8)]
    node.on_frame(0x000, nmt.command_frame(NMTCommand.STOP, DRIVE))
    node.on_frame(0x080, b"")
    node.on_frame(0x602, b"\x40\x17\x10\x00\x00\x00\x00\x00")  # SDO upload 0x1017
    assert port.of(0x182) == [bytes(8)] and port.of(0x582) == []
    node.stop()


def test_missing_eds_is_an_adapter_error(tmp_path: Path) -> None:
    with pytest.raises(AdapterError, match="cannot load EDS"):
        EmulatedNode("x", 5, tmp_path / "missing.eds", RecordingPort())


def test_bad_specs_are_refused() -> None:
    bus = can.Bus(interface="virtual", channel=f"emulate-{uuid.uuid4().hex}")
    try:
        with pytest.raises(ValueError, match="node id 2"):
            EmulatedNetwork(bus, [NodeSpec("a", 2, DRIVE_EDS), NodeSpec("b", 2, SONAR_EDS)])
        with pytest.raises(ValueError, match="known: drive, sonar"):
            EmulatedNetwork(bus, [NodeSpec("a", 2, DRIVE_EDS, behaviour="lidar")])
    finally:
        bus.shutdown()


# --------------------------------------------------------------------------
# virtual bus tier
# --------------------------------------------------------------------------
def wait_until(predicate: Callable[[], object], timeout: float = 1.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


class Recorder(can.Listener):
    """Every frame the master's Bus receives: (timestamp, cob_id, data)."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, int, bytes]] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def of(self, cob_id: int) -> list[tuple[float, bytes]]:
        return [(t, d) for t, c, d in list(self.frames) if c == cob_id]

    def data(self, cob_id: int) -> list[bytes]:
        return [d for _, d in self.of(cob_id)]

    def count(self, cob_id: int) -> int:
        return len(self.of(cob_id))

    def mark(self) -> int:
        return len(self.frames)

    def since(self, mark: int, cob_id: int) -> list[bytes]:
        return [d for _, c, d in list(self.frames)[mark:] if c == cob_id]


class Rig:
    """A canopen master and emulated nodes on one virtual channel."""

    def __init__(self, specs: list[NodeSpec]) -> None:
        self.channel = f"emulate-{uuid.uuid4().hex}"
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel)
        self.master_bus = can.Bus(interface="virtual", channel=self.channel)
        self.net = canopen.Network(self.master_bus)
        self.net.NOTIFIER_CYCLE = 0.05
        self.net.connect()
        self.rec = Recorder()
        self.net.notifier.add_listener(self.rec)
        self.remote: dict[int, canopen.RemoteNode] = {}
        for spec in specs:
            node = self.net.add_node(spec.node_id, str(spec.eds))
            node.sdo.RESPONSE_TIMEOUT = 0.15
            node.sdo.MAX_RETRIES = 1  # one attempt (0 would retry for ever)
            node.tpdo.read(from_od=True)
            node.rpdo.read(from_od=True)
            self.remote[spec.node_id] = node
        self.emu = run_nodes(specs, self.emu_bus)

    def close(self) -> None:
        self.emu.stop()
        self.net.disconnect()  # shuts the master bus down
        self.emu_bus.shutdown()

    def heartbeats(self, node_id: int) -> list[int]:
        return [d[0] for d in self.rec.data(0x700 + node_id)]

    def wait_heartbeat(self, node_id: int, code: int, timeout: float = 1.0) -> bool:
        mark = self.rec.mark()
        return wait_until(lambda: bytes((code,)) in self.rec.since(mark, 0x700 + node_id), timeout)

    def sync(self, n: int = 1, gap: float = 0.01) -> None:
        for _ in range(n):
            self.net.sync.transmit()
            time.sleep(gap)

    def quiet(self, seconds: float) -> None:
        time.sleep(seconds)


@pytest.fixture(autouse=True)
def no_leaks(caplog: pytest.LogCaptureFixture) -> Iterator[None]:
    """Fail a test that leaks a thread or a virtual channel, or during which
    candiag.emulate logged an error (a timer job or frame handler failed)."""
    before = set(threading.enumerate())
    channels_before = set(can.interfaces.virtual.channels)
    yield
    errors = [r for r in caplog.records if r.name.startswith("candiag") and r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]
    assert wait_until(lambda: set(threading.enumerate()) <= before, 2.0), (
        f"leaked threads: {set(threading.enumerate()) - before}"
    )
    assert set(can.interfaces.virtual.channels) <= channels_before, "leaked a virtual channel"


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig([NodeSpec("drive", DRIVE, DRIVE_EDS, HB_MS, "drive")])
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def drive(rig: Rig) -> canopen.RemoteNode:
    return rig.remote[DRIVE]


def intervals_ms(stamps: list[float]) -> list[float]:
    return [(b - a) * 1000 for a, b in zip(stamps, stamps[1:])]


def test_bootup_then_heartbeats_in_pre_operational(rig: Rig) -> None:
    assert wait_until(lambda: rig.rec.count(0x702) >= 3)
    assert rig.rec.data(0x702)[0] == b"\x00"
    assert set(rig.heartbeats(DRIVE)[1:]) == {0x7F}


def test_heartbeat_period_follows_1017(rig: Rig, drive: canopen.RemoteNode) -> None:
    assert wait_until(lambda: rig.rec.count(0x702) >= 8)
    stamps = [t for t, _ in rig.rec.of(0x702)[1:8]]
    assert 14 <= statistics.median(intervals_ms(stamps)) <= 35
    drive.sdo[0x1017].raw = 60
    mark = len(rig.rec.of(0x702))
    assert wait_until(lambda: len(rig.rec.of(0x702)) >= mark + 5, 2.0)
    stamps = [t for t, _ in rig.rec.of(0x702)[mark + 1 : mark + 5]]
    assert 45 <= statistics.median(intervals_ms(stamps)) <= 90


def test_heartbeat_zero_disables(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x1017].raw = 0
    time.sleep(0.03)
    mark = rig.rec.mark()
    rig.quiet(0.15)
    assert rig.rec.since(mark, 0x702) == []
    drive.sdo[0x1017].raw = HB_MS
    assert rig.wait_heartbeat(DRIVE, 0x7F)


def test_sdo_upload_download_and_aborts(drive: canopen.RemoteNode) -> None:
    assert drive.sdo[0x1018][1].raw == 0x0CAD
    assert drive.sdo[0x1000].raw == 0x00020192
    drive.sdo[0x60FF].raw = -500
    assert drive.sdo[0x60FF].raw == -500
    with pytest.raises(SdoAbortedError) as missing:
        drive.sdo.upload(0x5000, 0)
    assert missing.value.code == 0x06020000
    with pytest.raises(SdoAbortedError) as no_sub:
        drive.sdo.upload(0x1018, 9)
    assert no_sub.value.code == 0x06090011
    with pytest.raises(SdoAbortedError) as read_only:
        drive.sdo.download(0x6064, 0, b"\x01\x00\x00\x00")
    assert read_only.value.code == 0x06010002


def test_nmt_transitions_seen_in_heartbeats(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x01)
    assert rig.wait_heartbeat(DRIVE, 0x05)
    drive.nmt.send_command(0x02)
    assert rig.wait_heartbeat(DRIVE, 0x04)
    drive.nmt.send_command(0x80)
    assert rig.wait_heartbeat(DRIVE, 0x7F)
    rig.net.nmt.send_command(0x01)  # broadcast
    assert rig.wait_heartbeat(DRIVE, 0x05)
    assert rig.emu["drive"].state is NMTState.OPERATIONAL


def test_sdo_not_served_in_stopped(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x02)
    assert rig.wait_heartbeat(DRIVE, 0x04)
    with pytest.raises(SdoCommunicationError):
        drive.sdo.upload(0x1017, 0)
    drive.nmt.send_command(0x80)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.PRE_OPERATIONAL)
    assert drive.sdo[0x1017].raw == HB_MS


def test_reset_node_restores_objects_and_boots(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x60FF].raw = 1234
    drive.sdo[0x1017].raw = 40
    drive.nmt.send_command(0x01)
    assert rig.wait_heartbeat(DRIVE, 0x05)
    mark = rig.rec.mark()
    drive.nmt.send_command(0x81)
    assert wait_until(lambda: b"\x00" in rig.rec.since(mark, 0x702))
    assert rig.wait_heartbeat(DRIVE, 0x7F)
    assert drive.sdo[0x60FF].raw == 0
    assert drive.sdo[0x1017].raw == HB_MS  # the stored value, not the EDS's 100
    after = rig.rec.since(mark, 0x702)
    assert after[0] == b"\x00" and after.count(b"\x00") == 1  # no boot-up storm


def test_reset_communication_keeps_application_values(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x60FF].raw = 1234
    drive.sdo[0x1017].raw = 40
    mark = rig.rec.mark()
    rig.net.nmt.send_command(0x82)  # broadcast
    assert wait_until(lambda: b"\x00" in rig.rec.since(mark, 0x702))
    assert drive.sdo[0x1017].raw == HB_MS
    assert drive.sdo[0x60FF].raw == 1234


def test_pdos_gated_by_state(rig: Rig, drive: canopen.RemoteNode) -> None:
    rig.sync(3)
    drive.rpdo[1]["Target velocity"].raw = 300
    drive.rpdo[1].transmit()
    time.sleep(0.03)
    assert rig.rec.count(0x182) == 0
    assert drive.sdo[0x60FF].raw == 0  # RPDO ignored in pre-operational
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    rig.sync(3)
    assert wait_until(lambda: rig.rec.count(0x182) == 3)
    drive.nmt.send_command(0x02)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.STOPPED)
    mark = rig.rec.mark()
    rig.sync(3)
    drive.rpdo[1].transmit()
    time.sleep(0.03)
    assert rig.rec.since(mark, 0x182) == []
    drive.nmt.send_command(0x80)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.PRE_OPERATIONAL)
    assert drive.sdo[0x60FF].raw == 0


def test_sync_tpdo_every_nth_sync(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x1800][2].raw = 3
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    rig.sync(9)
    assert wait_until(lambda: rig.rec.count(0x182) == 3)
    time.sleep(0.02)
    assert rig.rec.count(0x182) == 3


def test_rpdo_applied_and_drive_follows(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    drive.rpdo[1]["Target velocity"].raw = 777
    drive.rpdo[1].transmit()
    assert wait_until(lambda: rig.emu["drive"].get_value(0x60FF) == 777)
    assert drive.sdo[0x60FF].raw == 777
    rig.sync(3, gap=0.02)
    assert wait_until(lambda: drive.tpdo[1]["Velocity actual value"].raw == 777)
    assert drive.tpdo[1]["Position actual value"].raw > 0


def test_synchronous_rpdo_applied_at_next_sync(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x1400][2].raw = 1
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    drive.rpdo[1]["Target velocity"].raw = 55
    drive.rpdo[1].transmit()
    time.sleep(0.03)
    assert rig.emu["drive"].get_value(0x60FF) == 0
    rig.sync(1)
    assert wait_until(lambda: rig.emu["drive"].get_value(0x60FF) == 55)


def test_rpdo_too_short_raises_length_emcy(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    rig.net.send_message(0x202, b"\x01\x02")
    assert wait_until(lambda: any(e.code == 0x8210 for e in drive.emcy.active))


def test_event_timer_tpdo(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.sdo[0x1801][5].raw = 20
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    mark = rig.rec.mark()
    time.sleep(0.2)
    sent = len(rig.rec.since(mark, 0x282))
    assert 5 <= sent <= 14
    assert rig.rec.data(0x282)[0] == b"\x27\x00"  # statusword
    drive.nmt.send_command(0x80)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.PRE_OPERATIONAL)
    mark = rig.rec.mark()
    time.sleep(0.08)
    assert rig.rec.since(mark, 0x282) == []


def test_emcy_raise_and_clear(rig: Rig, drive: canopen.RemoteNode) -> None:
    rig.emu["drive"].raise_emcy(0x2310, 0x03, b"\x01\x02")
    assert wait_until(lambda: len(drive.emcy.active) == 1)
    error = drive.emcy.active[0]
    assert (error.code, error.register, error.data) == (0x2310, 0x03, b"\x01\x02\x00\x00\x00")
    assert rig.rec.data(0x82)[-1] == b"\x10\x23\x03\x01\x02\x00\x00\x00"
    assert drive.sdo[0x1001].raw == 0x03
    rig.emu["drive"].clear_emcy()
    assert wait_until(lambda: len(drive.emcy.log) == 2)
    assert drive.emcy.active == [] and drive.emcy.log[-1].code == 0
    assert drive.sdo[0x1001].raw == 0


def test_fault_silent(rig: Rig, drive: canopen.RemoteNode) -> None:
    node = rig.emu["drive"]
    node.faults.silence()
    time.sleep(0.03)
    mark = rig.rec.mark()
    with pytest.raises(SdoCommunicationError):
        drive.sdo.upload(0x1017, 0)
    drive.nmt.send_command(0x81)
    time.sleep(0.1)
    assert rig.rec.frames[mark:] == []
    node.faults.silence(False)
    assert rig.wait_heartbeat(DRIVE, 0x7F)
    assert b"\x00" not in rig.rec.since(mark, 0x702)  # the reset was never heard


def test_fault_heartbeat_only(rig: Rig, drive: canopen.RemoteNode) -> None:
    rig.emu["drive"].faults.stop_heartbeat()
    time.sleep(0.03)
    mark = rig.rec.mark()
    time.sleep(0.1)
    assert drive.sdo[0x1017].raw == HB_MS  # still answers
    assert rig.rec.since(mark, 0x702) == []
    rig.emu["drive"].faults.stop_heartbeat(False)
    assert rig.wait_heartbeat(DRIVE, 0x7F)


def test_fault_babble(rig: Rig) -> None:
    faults = rig.emu["drive"].faults
    faults.babble(0x001, rate_hz=2000, data=b"\xff" * 8)
    time.sleep(0.2)
    faults.stop_babble()
    time.sleep(0.02)
    flooded = rig.rec.count(0x001)
    assert flooded >= 200, flooded  # 400 expected; generous for a loaded machine
    time.sleep(0.05)
    assert rig.rec.count(0x001) == flooded
    assert rig.rec.data(0x001)[0] == b"\xff" * 8


def test_fault_falls_to_stopped_by_itself(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x01)
    assert rig.wait_heartbeat(DRIVE, 0x05)
    rig.emu["drive"].fall_to(NMTState.STOPPED)
    assert rig.wait_heartbeat(DRIVE, 0x04)
    rig.emu["drive"].fall_to(NMTState.PRE_OPERATIONAL)
    assert rig.wait_heartbeat(DRIVE, 0x7F)
    drive.nmt.send_command(0x01)  # the master brings it back
    assert rig.wait_heartbeat(DRIVE, 0x05)


def test_fault_ignores_nmt(rig: Rig, drive: canopen.RemoteNode) -> None:
    drive.nmt.send_command(0x02)
    assert rig.wait_heartbeat(DRIVE, 0x04)
    rig.emu["drive"].faults.ignore_nmt()
    mark = rig.rec.mark()
    drive.nmt.send_command(0x81)
    drive.nmt.send_command(0x01)
    time.sleep(0.1)
    assert b"\x00" not in rig.rec.since(mark, 0x702)  # does not come back
    assert set(rig.rec.since(mark, 0x702)) == {b"\x04"}
    rig.emu["drive"].faults.ignore_nmt(False)
    drive.nmt.send_command(0x81)
    assert wait_until(lambda: b"\x00" in rig.rec.since(mark, 0x702))


def test_fault_corrupt_tpdo_length(rig: Rig, drive: canopen.RemoteNode) -> None:
    faults = rig.emu["drive"].faults
    faults.corrupt_tpdo_length(1, 3)
    drive.nmt.send_command(0x01)
    assert wait_until(lambda: rig.emu["drive"].state is NMTState.OPERATIONAL)
    rig.sync(2)
    assert wait_until(lambda: rig.rec.count(0x182) == 2)
    assert [len(d) for d in rig.rec.data(0x182)] == [3, 3]
    faults.corrupt_tpdo_length(1, None)
    rig.sync(1)
    assert wait_until(lambda: rig.rec.count(0x182) == 3)
    assert len(rig.rec.data(0x182)[-1]) == 8
    faults.clear()
    assert faults.active() == {}


def test_two_nodes_on_one_bus() -> None:
    rig = Rig([
        NodeSpec("drive", DRIVE, DRIVE_EDS, HB_MS, "drive"),
        NodeSpec("sonar", SONAR, SONAR_EDS, HB_MS, "sonar"),
    ])
    try:
        assert wait_until(lambda: rig.rec.count(0x702) and rig.rec.count(0x703))
        assert rig.rec.data(0x703)[0] == b"\x00"
        rig.net.nmt.send_command(0x01)
        assert wait_until(lambda: all(n.state is NMTState.OPERATIONAL for n in rig.emu))
        rig.sync(2)
        assert wait_until(lambda: rig.rec.count(0x183) == 2 and rig.rec.count(0x182) == 2)
        sonar = rig.remote[SONAR]
        ranges = [sonar.tpdo[1][f"Range.Range {i}"].raw for i in range(1, 5)]
        assert all(1000 <= r <= 2000 for r in ranges) and len(set(ranges)) > 1
        assert len(rig.rec.data(0x183)[-1]) == 8
    finally:
        rig.close()
