"""Node guarding (CiA 301) for nodes without heartbeat: the model says which
master guards a node, the observer watches the master's remote frames on
0x700+id and the node's toggling replies, and the emulated node answers
them as a device does."""

from __future__ import annotations

import shutil
import textwrap
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

from candiag.emulate import NodeSpec, run_nodes
from candiag.emulate.node import EmulatedNode
from candiag.emulate import nmt
from candiag.emulate.nmt import NMTCommand
from candiag.errors import ModelError
from candiag.model import load_model
from candiag.observers import build_observers
from candiag.observers.frames import FrameRouter

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
DRIVE_EDS = ROOT / "models" / "eds" / "drive.eds"

GUARDED = """\
buses: {can0: {interface: virtual, channel: CHANNEL}}
services: {CAN: {backend: observe}}
nodes: {drive: {node_id: 2, bus: can0, eds: e35.eds, guarded_by: CAN}}
observers:
  guard: {type: node_guard, node: drive}
"""


def guarded_model(tmp_path: Path, text: str = GUARDED, channel: str = "c"):
    shutil.copy(DATA / "e35.eds", tmp_path / "e35.eds")
    (tmp_path / "m.yaml").write_text(textwrap.dedent(text).replace("CHANNEL", channel))
    return load_model(tmp_path / "m.yaml")


def problems(tmp_path: Path, text: str) -> list[str]:
    with pytest.raises(ModelError) as info:
        guarded_model(tmp_path, text)
    return [line.replace(str(tmp_path / "m.yaml"), "m.yaml") for line in info.value.problems]


def test_guard_time_and_life_time_factor_come_from_the_eds(tmp_path):
    model = guarded_model(tmp_path)
    guard = model.observers["guard"]
    assert guard.connection == "drive.heartbeat" and guard.extra == ("CAN",)
    # e35.eds: 0x100C guard time 100 ms, 0x100D life time factor 4
    assert (guard.params["guard_ms"], guard.params["life_ms"], guard.params["answer_ms"]) == (100, 400, 100)
    assert model.derived_settle_ms() == 500.0  # its node life time, as a window


def test_a_guard_observer_needs_a_master_a_guard_time_and_no_heartbeat(tmp_path):
    assert problems(tmp_path, """\
        buses: {can0: {interface: virtual, channel: c}}
        services: {CAN: {backend: observe}}
        nodes:
          a: {node_id: 2, bus: can0, guard_ms: 100}
          b: {node_id: 3, bus: can0, guarded_by: CAN}
          c: {node_id: 4, bus: can0, guarded_by: CAN, guard_ms: 100, heartbeat_ms: 100}
          d: {node_id: 5, bus: can0, guarded_by: can0, guard_ms: 100}
          e: {node_id: 6, bus: can0, guarded_by: CAN, guard_ms: 100, life_factor: 2}
        observers:
          ga: {type: node_guard, node: a}
          gb: {type: node_guard, node: b}
          gc: {type: node_guard, node: c}
          ge: {type: node_guard, node: e, answer_ms: 250}
        """) == [
        "m.yaml:4:3: nodes.a.guarded_by: expected the service that guards the node (observer ga "
        "watches it), got nothing",
        "m.yaml:5:3: nodes.b.guard_ms: expected a guard time in ms > 0, from the model or the EDS's "
        "0x100C (observer gb watches it), got nothing",
        "m.yaml:6:3: nodes.c.heartbeat_ms: expected no heartbeat on a guarded node (CiA 301: one or "
        "the other; observer gc), got 100",
        "m.yaml:7:42: nodes.d.guarded_by: expected a service (the NMT master), got bus 'can0'",
        "m.yaml:13:46: observers.ge.answer_ms: expected a time up to the node life time (200 ms), got 250",
    ]


def rtr(cob_id: int) -> SimpleNamespace:
    return SimpleNamespace(arbitration_id=cob_id, is_extended_id=False, is_error_frame=False,
                           is_remote_frame=True, is_fd=False, dlc=1, data=b"")


def reply(cob_id: int, byte: int) -> SimpleNamespace:
    return SimpleNamespace(arbitration_id=cob_id, is_extended_id=False, is_error_frame=False,
                           is_remote_frame=False, is_fd=False, dlc=1, data=bytes([byte]))


def run(model, frames, until: float):
    logics = build_observers(model)
    guard = logics["guard"]
    guard.reset(0.0)
    router = FrameRouter(model, "can0", logics)
    changes = []
    for now, msg in frames + [(until, None)]:  # (time, None): a tick alone
        if msg is not None:
            router.route(now, msg)
        if (t := guard.tick(now)) is not None:
            changes.append((t.state.value, round(t.at, 3), t.detail))
    return guard, changes


def test_toggling_replies_are_ok_and_a_repeated_toggle_is_violated(tmp_path):
    model = guarded_model(tmp_path)
    frames = []
    for i, byte in enumerate((0x05, 0x85, 0x05, 0x85, 0x85, 0x05)):  # the 5th repeats its toggle
        frames += [(0.1 * i + 0.01, rtr(0x702)), (0.1 * i + 0.02, reply(0x702, byte))]
    guard, changes = run(model, frames, 0.6)
    assert changes == [("ok", 0.02, "operational, replied 0 ms ago"),
                       ("violated", 0.42, "guard reply toggle bit 1 repeated"),
                       ("ok", 0.52, "operational, replied 0 ms ago")]
    assert [n.what for n in guard.take_notices()] == [
        "guard reply toggle bit 1 repeated: a reply lost or the node reset"]
    assert (guard.requests, guard.replies) == (6, 6)


def test_an_unanswered_request_and_a_master_that_stopped_guarding(tmp_path):
    model = guarded_model(tmp_path)
    frames = [(0.01, rtr(0x702)), (0.02, reply(0x702, 0x05)), (0.11, rtr(0x702))]
    _, changes = run(model, frames + [(0.25, None), (0.3, reply(0x702, 0x85))], 0.3)
    assert changes[1:] == [("violated", 0.21, "no reply to the guard request of 140 ms ago (answer "
                            "within 100 ms)"), ("ok", 0.3, "operational, replied 0 ms ago")]
    _, changes = run(model, frames[:2], 1.0)
    assert changes[1:] == [("violated", 0.41, "no guard request for 990 ms (node life time 400 ms)")]


def test_a_reply_in_a_state_outside_the_set_is_violated(tmp_path):
    model = guarded_model(tmp_path)
    _, changes = run(model, [(0.01, rtr(0x702)), (0.02, reply(0x702, 0x7F))], 0.05)
    assert changes == [("violated", 0.02, "NMT state pre_operational, expected operational")]


class RecordingPort:
    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, cob_id: int, data: bytes) -> None:
        self.sent.append((cob_id, data))


def test_the_emulated_node_answers_guard_requests_with_its_state_and_a_toggle():
    port = RecordingPort()
    node = EmulatedNode("drive", 2, DRIVE_EDS, port, heartbeat_ms=0)
    node.on_remote(0x702)  # not powered on: no answer
    node.power_on()
    assert port.sent == [(0x702, b"\x00")]  # boot-up
    for _ in range(2):
        node.on_remote(0x702)
    node.on_remote(0x703)  # another node's
    node.on_frame(0x000, nmt.command_frame(NMTCommand.START, 2))
    node.on_remote(0x702)
    node.on_frame(0x000, nmt.command_frame(NMTCommand.RESET_NODE, 2))
    node.on_remote(0x702)
    node.faults.silence()
    node.on_remote(0x702)
    # boot-up, pre-operational (toggle 0, 1), operational (0), boot-up, pre-operational (0 again)
    assert [d for c, d in port.sent if c == 0x702] == [b"\x00", b"\x7f", b"\xff", b"\x05",
                                                        b"\x00", b"\x7f"]
    node.stop()


def test_guarding_an_emulated_node_on_a_virtual_bus(tmp_path):
    channel = f"guard-{uuid.uuid4().hex}"
    model = guarded_model(tmp_path, channel=channel)
    emu_bus = can.Bus(interface="virtual", channel=channel)
    master = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    network = run_nodes([NodeSpec("drive", 2, DRIVE_EDS, 0, "drive")], emu_bus)
    logics = build_observers(model)
    guard = logics["guard"]
    router = FrameRouter(model, "can0", logics)
    try:
        boot = master.recv(2.0)
        assert (boot.arbitration_id, bytes(boot.data)) == (0x702, b"\x00")
        master.send(can.Message(arbitration_id=0x000, data=b"\x01\x02", is_extended_id=False))
        guard.reset(time.monotonic())
        for _ in range(4):
            master.send(can.Message(arbitration_id=0x702, is_remote_frame=True, dlc=1,
                                    is_extended_id=False))
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:  # the request (own) and the node's reply
                msg = master.recv(0.5)
                if msg is None:
                    continue
                router.route(time.monotonic(), msg)
                if msg.arbitration_id == 0x702 and not msg.is_remote_frame:
                    break
        guard.tick(time.monotonic())
        assert guard.state.value == "ok", guard.detail
        assert (guard.requests, guard.replies) == (4, 4)
        assert guard.toggle == 1  # 0, 1, 0, 1
    finally:
        network.stop()
        emu_bus.shutdown()
        master.shutdown()
