"""Reading what waits on a bus without blocking (candiag.bus.drain): on
python-can's udp_multicast, in a private network namespace, the drain gives
exactly the frames python-can's own recv gives a second bus on the same
group, stamps included; elsewhere it is python-can's recv."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import can
import pytest

from candiag.bus.drain import MulticastDrain, RecvDrain, drain_for

from . import netns_helper

_NO_NETNS = netns_helper.unavailable()
try:
    import msgpack  # noqa: F401 - udp_multicast needs it
except ImportError:
    _NO_NETNS = _NO_NETNS or "udp_multicast needs msgpack"

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# runs as PID 1 of a private network namespace (loopback with multicast on)
_IN_NETNS = textwrap.dedent("""
    import json, socket, sys, time
    import can
    from candiag.bus.drain import MulticastDrain, RecvDrain, drain_for

    GROUP, PORT = "239.74.163.2", 43113

    def fields(m):
        return [m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
                m.dlc, m.data.hex(), m.is_fd, m.timestamp]

    def recv_all(read, n):
        out, deadline = [], time.monotonic() + 5
        while len(out) < n and time.monotonic() < deadline:
            m = read()
            if m is None:
                time.sleep(0.005)
            else:
                out.append(fields(m))
        return out

    sender = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT)
    theirs = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT, fd=False)
    ours = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT, fd=False)
    filtered = can.Bus(interface="udp_multicast", channel=GROUP, port=PORT,
                       can_filters=[{"can_id": 0x80, "can_mask": 0x7FF}])
    virtual = can.Bus(interface="virtual", channel="drain-test")
    drain = drain_for(ours)
    result = {"kind": type(drain).__name__,
              "filtered": type(drain_for(filtered)).__name__,
              "virtual": type(drain_for(virtual)).__name__,
              "empty": drain.read() is None}
    frames = [can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
              can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
              can.Message(arbitration_id=0x1ABCDEF0, data=b"\\x01\\x02", is_extended_id=True),
              can.Message(arbitration_id=0x702, is_remote_frame=True, dlc=1, is_extended_id=False),
              can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8, data=bytes(8)),
              can.Message(arbitration_id=0x123, data=bytes(12), is_fd=True, is_extended_id=False),
              can.Message(arbitration_id=0x7FF, data=b"\\xff", is_extended_id=False)]
    for m in frames:
        sender.send(m)
    result["theirs"] = recv_all(lambda: theirs.recv(timeout=0.0), len(frames) - 1)
    result["ours"] = recv_all(drain.read, len(frames) - 1)
    result["after"] = drain.read() is None  # the FD frame was passed over, not left
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.sendto(b"no frame at all", (GROUP, PORT))
    time.sleep(0.2)
    try:
        drain.read()
        result["junk"] = "read"
    except can.CanOperationError as exc:
        result["junk"] = str(exc)
    try:
        theirs.recv(timeout=1.0)
        result["their_junk"] = "read"
    except can.CanOperationError as exc:
        result["their_junk"] = str(exc)
    drain.close()
    sender.send(frames[1])
    got = ours.recv(timeout=1.0)  # the drain closed its duplicate of the descriptor, not the bus's
    result["bus_after_close"] = None if got is None else got.arbitration_id
    for bus in (sender, theirs, ours, filtered, virtual):
        bus.shutdown()
    print(json.dumps(result))
""")


@pytest.fixture(scope="module")
def in_netns() -> dict:
    if _NO_NETNS is not None:
        pytest.skip(_NO_NETNS)
    env = dict(os.environ, **{netns_helper.NETNS_ENV: "1"}, PYTHONPATH=ROOT)
    proc = subprocess.run(netns_helper.wrap([sys.executable, "-c", _IN_NETNS]), env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_multicast_drain_reads_exactly_what_python_can_reads(in_netns):
    assert in_netns["kind"] == "MulticastDrain"
    assert in_netns["empty"] is True  # nothing waits: None at once
    ours, theirs = in_netns["ours"], in_netns["theirs"]
    assert len(theirs) == 6  # every frame but the FD one (neither bus was opened for FD)
    assert [f[:-1] for f in ours] == [f[:-1] for f in theirs]
    assert [f[0] for f in ours] == [0x80, 0x181, 0x1ABCDEF0, 0x702, 0x004, 0x7FF]
    # the kernel's stamp of each datagram (SO_TIMESTAMPNS), as python-can reads it
    assert all(abs(a[-1] - b[-1]) < 0.05 for a, b in zip(ours, theirs))
    assert in_netns["after"] is True


def test_multicast_drain_refuses_a_datagram_that_is_no_frame_as_python_can_does(in_netns):
    assert in_netns["junk"] == in_netns["their_junk"] == "could not unpack received message"


def test_closing_the_drain_leaves_the_bus_open(in_netns):
    assert in_netns["bus_after_close"] == 0x181


def test_other_buses_are_read_with_python_cans_recv(in_netns):
    assert in_netns["filtered"] == "RecvDrain"  # software filters: python-can applies them
    assert in_netns["virtual"] == "RecvDrain"


def test_recv_drain_is_python_cans_recv_without_waiting():
    a = can.Bus(interface="virtual", channel="drain-recv", receive_own_messages=False)
    b = can.Bus(interface="virtual", channel="drain-recv")
    try:
        drain = drain_for(b)
        assert isinstance(drain, RecvDrain) and not isinstance(drain, MulticastDrain)
        assert drain.read() is None
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        msg = drain.read()
        assert msg is not None and msg.arbitration_id == 0x181 and bytes(msg.data) == b"\x01"
        assert drain.read() is None
        drain.close()  # nothing of its own to close: the bus reads on
        a.send(can.Message(arbitration_id=0x182, is_extended_id=False))
        assert b.recv(timeout=1.0).arbitration_id == 0x182
    finally:
        a.shutdown()
        b.shutdown()
