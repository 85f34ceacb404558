"""The mute fault: a node whose transmit path hung, cured by an NMT reset."""

from __future__ import annotations

import time
import uuid

import can

from candiag.emulate import NodeSpec, run_nodes
from candiag.model.types import NMTState

from .conftest import MODELS


def frames_for(bus: can.BusABC, seconds: float) -> list[can.Message]:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(timeout=0.02)
        if msg is not None:
            out.append(msg)
    return out


def test_mute_stops_everything_until_an_nmt_reset():
    channel = f"mute-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel)
    net = run_nodes([NodeSpec("drive", 2, MODELS / "eds" / "drive.eds", 20, "drive")], node_bus)
    try:
        drive = net["drive"]
        master.send(can.Message(arbitration_id=0x000, data=b"\x01\x02", is_extended_id=False))
        assert any(m.arbitration_id == 0x702 and m.data == b"\x05" for m in frames_for(master, 0.2))
        drive.faults.mute()
        frames_for(master, 0.05)  # drain
        assert [m for m in frames_for(master, 0.2) if m.arbitration_id == 0x702] == []
        assert drive.state is NMTState.OPERATIONAL  # it still runs, unheard
        master.send(can.Message(arbitration_id=0x000, data=b"\x81\x02", is_extended_id=False))
        after = frames_for(master, 0.2)
        assert after[0].arbitration_id == 0x702 and after[0].data == b"\x00"  # boot-up
        assert not drive.faults.muted and drive.state is NMTState.PRE_OPERATIONAL
    finally:
        net.stop()
        node_bus.shutdown()
        master.shutdown()
