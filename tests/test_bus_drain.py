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
    sender.send(frames[6])
    time.sleep(0.2)
    got = drain.wait(1.0)  # the junk skipped, the frame after it read
    result["junk"] = [drain.malformed, None if got is None else got.arbitration_id]
    junk.sendto(b"\\x81\\xa1x\\x01", (GROUP, PORT))  # msgpack, but no frame
    result["junk_alone"] = [drain.wait(1.0) is None, drain.malformed, drain.read() is None]
    try:  # (theirs has the first junk first)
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


def test_a_datagram_that_is_no_frame_is_counted_and_skipped_where_python_can_raises(in_netns):
    """python-can's recv raises for it, and a reader would take the bus for
    lost (closed, opened again after a backoff, frames missed meanwhile):
    the drain counts it and reads on."""
    assert in_netns["their_junk"] == "could not unpack received message"
    assert in_netns["junk"] == [1, 0x7FF]
    assert in_netns["junk_alone"] == [True, 2, True]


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


# -- decoding a datagram: the drain's against python-can's unpack_message ---------

_FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
           "channel", "dlc", "data", "is_fd", "bitrate_switch", "error_state_indicator", "is_rx")


def _outcome(decode, datagram: bytes, timestamp: float):
    """('frame', the fields) or ('error', its type and text)."""
    try:
        msg = decode(datagram, timestamp)
    except Exception as exc:  # noqa: BLE001 - whatever either raises, compared
        return "error", (type(exc), str(exc))
    return "frame", tuple(bytes(msg.data) if name == "data" else getattr(msg, name)
                          for name in _FIELDS)


def _same(a, b) -> bool:
    if a[0] != b[0] or a[0] == "error":
        return a == b
    return all(x == y or (x != x and y != y) for x, y in zip(a[1], b[1]))  # (NaN is NaN)


def _theirs(datagram: bytes, timestamp: float):
    from can.interfaces.udp_multicast.utils import unpack_message

    return unpack_message(datagram, replace={"timestamp": timestamp}, check=True)


def _canonical(**changes) -> dict:
    """python-can's pack_message mapping of a classic data frame, changed."""
    fields = {"timestamp": 1.5, "arbitration_id": 0x181, "is_extended_id": False,
              "is_remote_frame": False, "is_error_frame": False, "channel": None, "dlc": 2,
              "data": b"\x01\x02", "is_fd": False, "bitrate_switch": False,
              "error_state_indicator": False}
    fields.update(changes)
    return fields


def test_decoding_gives_python_cans_frames_and_refuses_what_it_refuses():
    msgpack = pytest.importorskip("msgpack")
    from can.interfaces.udp_multicast.utils import pack_message

    from candiag.bus.drain import MulticastFrame, decode_datagram

    sent = [can.Message(arbitration_id=0x80, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02", is_extended_id=True),
            can.Message(arbitration_id=0x702, is_remote_frame=True, dlc=1, is_extended_id=False),
            can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8, data=bytes(8)),
            can.Message(arbitration_id=0x123, data=bytes(12), is_fd=True, bitrate_switch=True,
                        error_state_indicator=True, is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=b"\xff", is_extended_id=False, channel="can0")]
    good = [pack_message(m) for m in sent]
    bad = {  # each refused by python-can's Message._check or its constructor
        "standard id 0x800": _canonical(arbitration_id=0x800),
        "extended id 2**29": _canonical(arbitration_id=1 << 29, is_extended_id=True),
        "negative id": _canonical(arbitration_id=-1),
        "dlc over data": _canonical(dlc=3),
        "dlc under data": _canonical(dlc=1),
        "dlc 9 classic": _canonical(dlc=9, data=bytes(9)),
        "dlc 65 FD": _canonical(dlc=65, data=bytes(65), is_fd=True),
        "negative dlc": _canonical(dlc=-1),
        "remote and error": _canonical(is_remote_frame=True, is_error_frame=True),
        "remote FD": _canonical(is_remote_frame=True, is_fd=True),
        "bitrate switch classic": _canonical(bitrate_switch=True),
        "error state indicator classic": _canonical(error_state_indicator=True),
        "unknown key": {**_canonical(), "colour": "red"},
        "check as a key": {**_canonical(), "check": False},
        "id a string": _canonical(arbitration_id="0x181"),
        "data a string": _canonical(data="ab"),
    }
    odd = {  # python-can takes these too (most the drain leaves to it)
        "no timestamp": {k: v for k, v in _canonical().items() if k != "timestamp"},
        "is_rx instead of data, remote": {**{k: v for k, v in _canonical(
            is_remote_frame=True).items() if k != "data"}, "is_rx": False},
        "data as a list": _canonical(data=[1, 2]),
        "no dlc": {k: v for k, v in _canonical().items() if k != "dlc"},
        "dlc None": _canonical(dlc=None),
        "flags as ints": _canonical(is_extended_id=1),
        "remote with data": _canonical(is_remote_frame=True, dlc=1),
    }
    datagrams = good + [msgpack.packb(v, use_bin_type=True) for v in (*bad.values(), *odd.values())]
    datagrams += [b"no frame at all", b"", msgpack.packb([1, 2, 3]), msgpack.packb(7),
                  good[1] + b"\x00", good[1][:-1]]
    for datagram in datagrams:
        for stamp in (1.7e9, 0.0, -1.0):
            ours, theirs = _outcome(decode_datagram, datagram, stamp), _outcome(_theirs, datagram, stamp)
            assert _same(ours, theirs), (datagram, stamp, ours, theirs)
    for datagram in good:  # what python-can's sender sends is read without it
        assert type(decode_datagram(datagram, 2.0)) is MulticastFrame
    for name, mapping in bad.items():
        assert _outcome(_theirs, msgpack.packb(mapping, use_bin_type=True), 1.0)[0] == "error", name
    for name, mapping in odd.items():
        assert _outcome(_theirs, msgpack.packb(mapping, use_bin_type=True), 1.0)[0] == "frame", name
    remote = decode_datagram(msgpack.packb(_canonical(is_remote_frame=True, dlc=1)), 1.0)
    assert remote.data == b"" and remote.dlc == 1  # python-can drops a remote frame's data


def test_decoding_matches_python_can_on_random_mappings():
    """Mappings drawn from good and bad values of every key, some keys
    left out or added: the drain's decoding and python-can's agree on every
    one (the frame's fields, or the error's type and text)."""
    msgpack = pytest.importorskip("msgpack")
    import random

    from candiag.bus.drain import MulticastFrame, decode_datagram

    flags = [False, True, 0, 1, None, "", "x"]
    pool = {"timestamp": [1.0, -5.0, "t"],
            "arbitration_id": [0, 0x7FF, 0x800, 0x1FFFFFFF, 0x20000000, -1, 2.5, True, "1", None],
            "is_extended_id": flags, "is_remote_frame": flags, "is_error_frame": flags,
            "channel": [None, "can0", 3, b"c", [1]],
            "dlc": [0, 1, 2, 8, 9, 12, 64, 65, -1, None, 2.0, True],
            "data": [b"", b"\x01\x02", bytes(8), bytes(12), bytes(64), bytes(65), [1, 2], "ab",
                     None, 3],
            "is_fd": flags, "bitrate_switch": flags, "error_state_indicator": flags}
    rng = random.Random(7)
    fast = 0
    for _ in range(4000):
        mapping = {key: rng.choice(values) for key, values in pool.items()}
        if rng.random() < 0.5:  # mostly a plausible frame: the data as long as the DLC says
            mapping["data"] = bytes(rng.choice([0, 1, 2, 8, 12, 64]))
            mapping["dlc"] = len(mapping["data"])
            mapping.update({k: rng.choice([False, False, True]) for k in pool if k.startswith(
                ("is_", "bitrate", "error"))})
            mapping["arbitration_id"] = rng.choice([0x80, 0x7FF, 0x800, 0x1ABCDEF0])
        if rng.random() < 0.1:
            del mapping[rng.choice(list(mapping))]
        if rng.random() < 0.05:
            mapping[rng.choice(["is_rx", "check", "other"])] = rng.choice([False, True])
        datagram = msgpack.packb(mapping, use_bin_type=True)
        stamp = rng.choice([1.7e9, 1.7e9, -1.0])
        ours, theirs = _outcome(decode_datagram, datagram, stamp), _outcome(_theirs, datagram, stamp)
        assert _same(ours, theirs), (mapping, stamp, ours, theirs)
        if ours[0] == "frame" and type(decode_datagram(datagram, stamp)) is MulticastFrame:
            fast += 1
    assert fast > 200  # the drain's own decoding was tried, not only python-can's (317)
