"""Emulated CANopen nodes (candiag.emulate) and their reinitialisation
(candiag.bus.nodes.NodeRepairer) over real SocketCAN.

The robot's drive (node 2, models/eds/drive.eds, heartbeat 100 ms) runs on one
socketcan Bus; the repairer has a Bus of its own and a third Bus sniffs the
wire, so that what the kernel carried is checked frame by frame: NMT reset,
boot-up, the SDO configuration (0x1017 = 100 ms) as request and answer, NMT
start, an operational heartbeat. A muted node (its transmit path hung) is cured
by the reset; a node that ignores NMT gives a failed report that names the
boot-up step.

Timeouts are the repairer's defaults (SDO answer, margin of the operational
heartbeat) and the model's boot_timeout_ms (2 s), all scaled by
CANDIAG_TIME_SCALE: upper bounds only, a reinitialisation takes about 120 ms
in the guest. The one bound that is waited out whole is the boot-up of the node
that ignores NMT, so that one is short: 100 ms, scaled (an emulated boot-up
answers a reset within about 15 ms in the guest).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import can
import pytest

from candiag.bus.nodes import NodeRepairError, NodeRepairer, NodeStep, Timeouts
from candiag.emulate import EmulatedNetwork, NodeSpec, run_nodes
from candiag.model.types import Model, NMTState
from candiag.repair import plan_repair

pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parents[2]
DRIVE_EDS = ROOT / "models" / "eds" / "drive.eds"
NODE_ID = 2
HEARTBEAT = 0x700 + NODE_ID
SDO_RX, SDO_TX = 0x600 + NODE_ID, 0x580 + NODE_ID
HB_MS = 100
#: NMT states in a heartbeat
BOOT_UP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F


def drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(0)) is not None:
        got.append(msg)
    return got


def wire(frames: list[can.Message]) -> list[tuple[int, bytes]]:
    return [(m.arbitration_id, bytes(m.data)) for m in frames if not m.is_error_frame]


class Rig:
    """The emulated drive on its own socketcan Bus, the repairer on another, a
    sniffer on a third, all on one vcan interface."""

    def __init__(self, model: Model, channel: str, timeouts: Timeouts) -> None:
        self.emu_bus = can.Bus(interface="socketcan", channel=channel)
        self.repair_bus = can.Bus(interface="socketcan", channel=channel)
        self.sniffer = can.Bus(interface="socketcan", channel=channel)
        self.emu: EmulatedNetwork = run_nodes(
            [NodeSpec("drive", NODE_ID, DRIVE_EDS, HB_MS, "drive")], self.emu_bus)
        self.drive = self.emu["drive"]
        self.repairer = NodeRepairer(model, "can0", self.repair_bus, timeouts=timeouts)

    def close(self) -> None:
        self.repairer.close()
        self.emu.stop()
        for bus in (self.emu_bus, self.repair_bus, self.sniffer):
            bus.shutdown()

    def heartbeats(self, wait_s: float, count: int | None = None) -> list[int]:
        """The drive's heartbeat states seen within ``wait_s`` from now (or the
        first ``count`` of them)."""
        states: list[int] = []
        deadline = time.monotonic() + wait_s
        while (left := deadline - time.monotonic()) > 0 and (count is None or len(states) < count):
            msg = self.sniffer.recv(left)
            if msg is not None and msg.arbitration_id == HEARTBEAT and msg.data:
                states.append(msg.data[0])
        return states


def scaled_timeouts(factor: float, **fields: float) -> Timeouts:
    base = Timeouts()
    return Timeouts(**{"boot_s": base.boot_s, "sdo_s": base.sdo_s * factor,
                       "sdo_retries": base.sdo_retries,
                       "heartbeat_factor": base.heartbeat_factor,
                       "margin_s": base.margin_s * factor, **fields})


@pytest.fixture
def rig(robot_on, channel, timeout, eventually) -> Iterator[Rig]:
    model = robot_on(channel)
    r = Rig(model, channel, scaled_timeouts(timeout(1), boot_s=timeout(2.0)))
    try:
        # Powered on: boot-up, then pre-operational heartbeats every 100 ms.
        eventually(lambda: r.drive.state is NMTState.PRE_OPERATIONAL, 2, "the drive did not boot")
        yield r
    finally:
        r.close()


def test_emulated_node_boots_and_beats_over_socketcan(rig: Rig, timeout):
    # The sniffer was open before the node powered on: its boot-up comes first.
    assert rig.heartbeats(timeout(0.5), count=4) == [BOOT_UP] + [PRE_OPERATIONAL] * 3


def test_reinit_round_trip_on_the_wire(rig: Rig, robot: Model, timeout, capsys):
    rig.drive.set_value(0x1017, 0, 250)  # a wrong heartbeat period the configuration fixes
    rig.drive.set_value(0x60FF, 0, 1234)  # an application value a reset node clears
    drain(rig.sniffer)
    report = rig.repairer.reinit("drive")
    assert report.ok, report.to_json()
    assert [s.name for s in report.steps] == [
        "reset", "boot_up", "sdo 0x1017:00", "start", "operational"]
    assert rig.drive.state is NMTState.OPERATIONAL
    assert rig.drive.get_value(0x1017) == HB_MS
    assert rig.drive.get_value(0x60FF) == 0

    # What the kernel carried, in order (the node's own heartbeats interleaved).
    frames = wire(drain(rig.sniffer))
    ids = [cob_id for cob_id, _ in frames]
    reset = frames.index((0x000, bytes([0x81, NODE_ID])))
    boot = frames.index((HEARTBEAT, bytes([BOOT_UP])))
    sdo_request = ids.index(SDO_RX)
    sdo_answer = ids.index(SDO_TX)
    start = frames.index((0x000, bytes([0x01, NODE_ID])))
    operational = frames.index((HEARTBEAT, bytes([OPERATIONAL])))
    assert reset < boot < sdo_request < sdo_answer < start < operational, frames
    assert frames[sdo_request][1][:4] == bytes([0x2B, 0x17, 0x10, 0x00])  # download 2 bytes
    assert frames[sdo_request][1][4:6] == HB_MS.to_bytes(2, "little")
    assert frames[sdo_answer][1][:4] == bytes([0x60, 0x17, 0x10, 0x00])  # download ok
    assert ids.count(SDO_RX) == ids.count(SDO_TX) == 2  # download, then the read back

    # Operational heartbeats at the configured period go on.
    assert rig.heartbeats(timeout(0.5), count=3) == [OPERATIONAL] * 3
    with capsys.disabled():
        print(f"\nreinit round trip over socketcan: {report.duration_s * 1e3:.0f} ms; steps "
              + ", ".join(f"{s.name} {s.duration_s * 1e3:.0f}" for s in report.steps))


def test_muted_node_is_cured_by_the_reinit(rig: Rig, timeout):
    rig.drive.faults.mute()
    time.sleep(timeout(0.05))  # a heartbeat being sent as the switch flipped is in by now
    drain(rig.sniffer)
    # Muted: it still hears the bus but sends nothing (3 heartbeat periods, real time:
    # the node's timers are real time whatever the guest's speed).
    assert rig.heartbeats(3 * HB_MS / 1e3) == []
    report = rig.repairer.reinit("drive")
    assert report.ok, report.to_json()
    assert not rig.drive.faults.muted
    assert rig.drive.state is NMTState.OPERATIONAL
    drain(rig.sniffer)
    assert rig.heartbeats(timeout(0.5), count=3) == [OPERATIONAL] * 3


def test_node_that_ignores_nmt_gives_a_failed_report(robot_on, channel, timeout, eventually):
    # The boot-up wait is the duration of this failing step: short, and scaled (an
    # emulated boot-up answers a reset in about 10 ms, in the guest too).
    boot_s = timeout(0.1)
    r = Rig(robot_on(channel), channel, scaled_timeouts(timeout(1), boot_s=boot_s))
    try:
        eventually(lambda: r.drive.state is NMTState.PRE_OPERATIONAL, 2, "the drive did not boot")
        r.drive.faults.ignore_nmt()
        report = r.repairer.reinit(NODE_ID)  # by node id
        assert not report.ok
        assert [s.name for s in report.steps] == ["reset", "boot_up"]
        failed = report.failed_step
        assert failed is not None and failed.step is NodeStep.BOOT_UP
        assert failed.detail.startswith(
            f"no boot-up within {boot_s * 1e3:.0f} ms; heartbeats kept coming in state "
            f"pre_operational"), failed.detail
        assert failed.duration_s >= boot_s * 0.9
        assert "failed at boot_up" in report.describe()
        assert report.to_json()["failed_step"] == "boot_up"
        assert r.drive.state is NMTState.PRE_OPERATIONAL  # the reset was not obeyed

        # Through the Supervisor's executor the failure is an error carrying the report.
        [step] = plan_repair(r.repairer.model, ["drive"]).steps
        with pytest.raises(NodeRepairError) as raised:
            r.repairer.execute(step)
        assert raised.value.report.failed_step is not None
        assert raised.value.report.failed_step.step is NodeStep.BOOT_UP
    finally:
        r.close()
