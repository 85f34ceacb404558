"""Real SocketCAN on vcan: what candiag relies on, checked against the kernel.

Frames between two python-can socketcan Buses; kernel filters (read back from
the socket) and error frames passing them; the interface going down and up and
being removed; and a canopen SDO round trip between a RemoteNode and a LocalNode
on two Networks, as a first smoke test of canopen over SocketCAN.

Kernel behaviour these tests pin (Linux 6.1, vcan; see tools/vmtest/README.md):

- A frame with CAN_ERR_FLAG is NOT rejected when a program sends it: vcan
  echoes it and the other raw sockets receive it as an error frame, by their
  error mask and regardless of their can_filters. That is how these tests make
  error frames; a real controller makes them itself.
- Every frame on vcan comes from this host, so python-can marks received
  frames ``is_rx=False`` (MSG_DONTROUTE): is_rx tells nothing on vcan.
- Interface down: send raises CanOperationError 100 (ENETDOWN), every time; a
  bound socket's next recv raises ENETDOWN once, then recv times out as usual.
  After ``ip link set up`` the same Bus objects work again.
- Interface removed: send raises 6 (ENXIO), the next recv raises 19 (ENODEV)
  once. A new interface of the same name does not revive the old Bus (it is
  bound to the old ifindex): a new Bus is needed.

"Not received" is checked without sleeping: a matching frame sent after the
ones that must be dropped arrives after them, so once it is in, anything that
got through the filter would already be queued.
"""

from __future__ import annotations

import socket
import struct
import time

import can
import pytest

pytestmark = pytest.mark.socketcan

SOL_CAN_RAW = 101
CAN_RAW_FILTER = 1
CAN_RAW_ERR_FILTER = 2
CAN_ERR_FLAG = 0x20000000
CAN_EFF_FLAG = 0x80000000
CAN_ERR_CRTL = 0x00000004      # error class: controller problems (data[1])
CAN_ERR_CRTL_RX_PASSIVE = 0x10  # data[1]: reached error-passive level on RX
ENXIO, ENODEV, ENETDOWN = 6, 19, 100


def drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(0)) is not None:
        got.append(msg)
    return got


def recv_until(bus: can.BusABC, arbitration_id: int, timeout: float) -> list[can.Message]:
    """Frames received up to and including the first one with ``arbitration_id``."""
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None:
            break
        got.append(msg)
        if msg.arbitration_id == arbitration_id and not msg.is_error_frame:
            return got
    pytest.fail(f"0x{arbitration_id:X} did not arrive within {timeout:g} s; got {got}")


# -- frames ---------------------------------------------------------------------------------

FRAMES = {
    "standard": dict(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"),
    "extended": dict(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=bytes(range(8))),
    "empty": dict(arbitration_id=0x7FF, is_extended_id=False, data=b""),
    "remote": dict(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
    "fd": dict(arbitration_id=0x42, is_extended_id=False, is_fd=True, bitrate_switch=True,
               data=bytes(range(64))),
}


@pytest.mark.parametrize("kind", FRAMES)
def test_a_frame_goes_from_one_bus_to_another(make_bus, timeout, kind):
    fd = FRAMES[kind].get("is_fd", False)
    tx, rx = make_bus(fd=fd), make_bus(fd=fd)
    sent = can.Message(**FRAMES[kind])
    before = time.time()
    tx.send(sent, timeout=timeout(1))
    got = rx.recv(timeout(2))
    assert got is not None, "nothing received"
    assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
    assert got.channel == tx.channel
    # Kernel receive timestamps are wall clock.
    assert before - 1 <= got.timestamp <= time.time() + 1
    # Every frame on vcan was made on this host: python-can calls them all "not rx".
    assert got.is_rx is False
    assert drain(tx) == [], "a socket does not receive its own frames by default"


def test_own_frames_come_back_only_when_asked_for(make_bus, timeout):
    plain, own = make_bus(), make_bus(receive_own_messages=True)
    own.send(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"o"))
    echo = own.recv(timeout(2))
    assert echo is not None and echo.arbitration_id == 0x55 and echo.is_rx is False
    got = plain.recv(timeout(2))
    assert got is not None and got.arbitration_id == 0x55
    plain.send(can.Message(arbitration_id=0x56, is_extended_id=False))
    assert recv_until(own, 0x56, timeout(2))[-1].arbitration_id == 0x56
    assert drain(plain) == []


def test_frames_keep_their_order(make_bus, timeout):
    tx, rx = make_bus(), make_bus()
    for i in range(50):
        tx.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i])))
    got = recv_until(rx, 0x100 + 49, timeout(5))
    assert [m.arbitration_id for m in got] == [0x100 + i for i in range(50)]


# -- kernel filters and error frames --------------------------------------------------------


def _kernel_filters(bus: can.BusABC) -> list[tuple[int, int]]:
    raw = bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, 8 * 16)
    return [struct.unpack_from("=II", raw, i) for i in range(0, len(raw), 8)]


def _error_frame(data1: int = CAN_ERR_CRTL_RX_PASSIVE) -> can.Message:
    return can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                       data=bytes([0, data1, 0, 0, 0, 0, 0, 0]))


def test_can_filters_are_kernel_filters(make_bus, timeout):
    tx = make_bus()
    rx = make_bus(can_filters=[{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    # python-can installed them in the kernel (an 11-bit id only: EFF in the mask).
    assert _kernel_filters(rx) == [(0x123, CAN_EFF_FLAG | 0x7FF)]
    assert rx._is_filtered is True  # so python-can does no filtering of its own
    for arbitration_id, extended in ((0x124, False), (0x123, True), (0x523, False)):
        tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=extended))
    tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"fence"))
    got = recv_until(rx, 0x123, timeout(2))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
        (0x123, False, b"fence")]
    assert drain(rx) == []


def test_set_filters_replaces_the_kernel_filters(make_bus, timeout):
    tx, rx = make_bus(), make_bus(can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    rx.set_filters([{"can_id": 0x20, "can_mask": 0x7F0, "extended": False}])
    assert _kernel_filters(rx) == [(0x20, CAN_EFF_FLAG | 0x7F0)]
    for arbitration_id in (0x10, 0x2F, 0x30, 0x21):
        tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False))
    assert [m.arbitration_id for m in recv_until(rx, 0x21, timeout(2))] == [0x2F, 0x21]


def test_error_frames_pass_the_filters(make_bus, timeout):
    """An error frame sent from user space is accepted (not rejected) and delivered as one."""
    tx = make_bus()
    rx = make_bus(can_filters=[{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    assert rx.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER) == 0x1FFFFFFF  # all classes
    tx.send(_error_frame())
    # And from a plain raw socket, the way a C program would: accepted too.
    raw = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        raw.bind((tx.channel,))
        frame = struct.pack("=IB3x8s", CAN_ERR_FLAG | CAN_ERR_CRTL, 8,
                            bytes([0, 0x04, 0, 0, 0, 0, 0, 0]))
        assert raw.send(frame) == 16
    finally:
        raw.close()
    tx.send(can.Message(arbitration_id=0x123, is_extended_id=False))
    got = recv_until(rx, 0x123, timeout(2))
    assert [(m.is_error_frame, m.arbitration_id, m.data[1]) for m in got[:2]] == [
        (True, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE), (True, CAN_ERR_CRTL, 0x04)]
    assert len(got) == 3


def test_an_error_mask_of_zero_drops_error_frames(make_bus, timeout):
    tx, rx = make_bus(), make_bus()
    rx.socket.setsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 0)
    tx.send(_error_frame())
    tx.send(can.Message(arbitration_id=0x321, is_extended_id=False))
    assert [m.is_error_frame for m in recv_until(rx, 0x321, timeout(2))] == [False]


# -- the interface going down, coming back, going away --------------------------------------


def _send_error(bus: can.BusABC, arbitration_id: int) -> int | None:
    try:
        bus.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False), timeout=1)
    except can.CanOperationError as exc:
        return exc.error_code
    return None


def _recv_error(bus: can.BusABC, wait: float) -> int | None:
    try:
        bus.recv(wait)
    except can.CanOperationError as exc:
        return exc.error_code
    return None


def test_interface_down_and_up_again(make_bus, scratch_iface, ip, timeout):
    tx, rx = make_bus(scratch_iface), make_bus(scratch_iface)
    down = ip("link", "set", scratch_iface, "down")
    assert down.returncode == 0, down.stderr
    assert _send_error(tx, 0x1) == ENETDOWN
    assert _send_error(tx, 0x2) == ENETDOWN, "each send while down fails"
    # The bound receiver is told once, then waits as usual.
    assert _recv_error(rx, 0) == ENETDOWN
    assert _recv_error(rx, 0) is None
    up = ip("link", "set", scratch_iface, "up")
    assert up.returncode == 0, up.stderr
    # The same Bus objects work again; nothing sent while down was kept.
    tx.send(can.Message(arbitration_id=0x3, is_extended_id=False))
    assert [m.arbitration_id for m in recv_until(rx, 0x3, timeout(2))] == [0x3]


def test_interface_removed_needs_a_new_bus(make_bus, scratch_iface, ip, timeout):
    tx, rx = make_bus(scratch_iface), make_bus(scratch_iface)
    gone = ip("link", "del", "dev", scratch_iface)
    assert gone.returncode == 0, gone.stderr
    assert _send_error(tx, 0x1) == ENXIO
    assert _recv_error(rx, 0) == ENODEV
    assert _recv_error(rx, 0) is None
    # The same name again is another interface: the old Buses stay dead.
    assert ip("link", "add", "dev", scratch_iface, "type", "vcan").returncode == 0
    assert ip("link", "set", scratch_iface, "up").returncode == 0
    assert _send_error(tx, 0x2) == ENXIO
    new_tx, new_rx = make_bus(scratch_iface), make_bus(scratch_iface)
    new_tx.send(can.Message(arbitration_id=0x4, is_extended_id=False))
    assert [m.arbitration_id for m in recv_until(new_rx, 0x4, timeout(2))] == [0x4]
    assert rx.recv(0) is None


# -- canopen over socketcan -----------------------------------------------------------------


def _object_dictionary():
    import canopen
    from canopen.objectdictionary import ODVariable, datatypes

    od = canopen.ObjectDictionary()
    for index, name, dtype, access, default in (
        (0x1000, "Device type", datatypes.UNSIGNED32, "ro", 0x00020192),
        (0x1017, "Producer heartbeat time", datatypes.UNSIGNED16, "rw", 0),
        (0x2000, "Setpoint", datatypes.UNSIGNED32, "rw", 0),
        (0x2001, "Label", datatypes.VISIBLE_STRING, "rw", "unset"),
    ):
        var = ODVariable(name, index)
        var.data_type, var.access_type, var.default = dtype, access, default
        od.add_object(var)
    return od


def test_canopen_sdo_round_trip(make_bus, timeout):
    import canopen

    node_id = 0x25
    master_bus, slave_bus, sniffer = make_bus(), make_bus(), make_bus()
    master, slave = canopen.Network(master_bus), canopen.Network(slave_bus)
    master.connect()
    slave.connect()
    try:
        local = canopen.LocalNode(node_id, _object_dictionary())
        slave.add_node(local)
        remote = master.add_node(node_id, _object_dictionary())
        remote.sdo.RESPONSE_TIMEOUT = timeout(0.5)

        assert remote.sdo[0x1000].raw == 0x00020192                # expedited upload
        remote.sdo[0x2000].raw = 0xDEADBEEF                          # expedited download
        assert local.sdo[0x2000].raw == 0xDEADBEEF
        assert remote.sdo[0x2000].raw == 0xDEADBEEF
        remote.sdo[0x2001].raw = "candiag over real SocketCAN"      # segmented both ways
        assert local.sdo[0x2001].raw == "candiag over real SocketCAN"
        assert remote.sdo[0x2001].raw == "candiag over real SocketCAN"
        with pytest.raises(canopen.SdoAbortedError) as aborted:
            remote.sdo.upload(0x3000, 0)
        assert aborted.value.code == 0x06020000                     # object does not exist
        with pytest.raises(canopen.SdoAbortedError) as aborted:
            remote.sdo.download(0x1000, 0, b"\0\0\0\0")
        assert aborted.value.code == 0x06010002                     # read-only
    finally:
        master.disconnect()
        slave.disconnect()

    # On the wire: requests to 0x600+id, answers from 0x580+id, one for one.
    ids = [m.arbitration_id for m in drain(sniffer)]
    assert set(ids) == {0x600 + node_id, 0x580 + node_id}
    assert ids.count(0x600 + node_id) == ids.count(0x580 + node_id) >= 6
