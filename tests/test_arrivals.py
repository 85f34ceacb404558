"""The kernel's arrival times of one TCP connection's segments
(candiag.sources.arrivals): the byte-offset bookkeeping on its own, then a
real packet ring on a loopback connection (needs CAP_NET_RAW, as the agent
on a robot has; skipped without it)."""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest

from candiag.sources import arrivals
from candiag.sources.arrivals import Coverage, open_ring, segment

SYN, ACK, PSH = 0x02, 0x10, 0x08
ROOT = str(Path(__file__).resolve().parents[1])


# -- offsets from sequence numbers --------------------------------------------------
def test_coverage_counts_from_the_syn_ack_and_moves_only_in_order() -> None:
    cov = Coverage()
    assert cov.add(ACK | PSH, 1000, 10) is None  # not synced: nothing can be told
    assert cov.add(SYN | ACK, 999, 0) is None and cov.isn == 999
    assert cov.add(ACK, 1000, 0) is None  # a bare ACK carries no bytes
    assert cov.add(ACK | PSH, 1000, 10) == 10
    assert cov.add(ACK | PSH, 1010, 5) == 15
    assert cov.add(ACK | PSH, 1000, 10) is None  # sent again: nothing new
    assert cov.add(ACK | PSH, 1012, 8) == 20  # overlapping: the new part counts


def test_a_segment_after_a_gap_covers_nothing_until_the_gap_is_filled() -> None:
    """No byte is ever stamped before it came: the bytes after a gap were
    not readable before the gap's bytes came, so the segment that fills it
    carries the mark for both."""
    cov = Coverage()
    cov.add(SYN | ACK, 0, 0)
    assert cov.add(ACK, 1, 100) == 100
    assert cov.add(ACK, 201, 100) is None  # 100..200 missing
    assert cov.add(ACK, 301, 50) is None
    assert cov.covered == 100
    assert cov.add(ACK, 101, 100) == 350  # filled: all of it by this segment's arrival


def test_what_the_reader_has_read_resyncs_after_a_segment_the_ring_dropped() -> None:
    cov = Coverage()
    cov.add(SYN | ACK, 0, 0)
    cov.add(ACK, 1, 100)
    assert cov.add(ACK, 201, 100) is None  # the ring dropped 100..200
    cov.skip_to(250)  # the tap read up to 250: it had all come
    assert cov.covered == 300  # the segment ahead is taken in
    assert cov.add(ACK, 301, 10) == 310  # in order again


def test_sequence_numbers_wrap_and_offsets_go_on() -> None:
    cov = Coverage()
    isn = 2**32 - 50
    cov.add(SYN | ACK, isn, 0)
    assert cov.add(ACK, isn + 1, 40) == 40
    assert cov.add(ACK, (isn + 41) % 2**32, 100) == 140  # across the wrap
    assert cov.add(ACK, (isn + 141) % 2**32, 10) == 150
    cov.skip_to(2**32 + 5)  # past 4 GiB: the offsets are not cut to 32 bits
    assert cov.add(ACK, (isn + 1 + 2**32 + 5) % 2**32, 7) == 2**32 + 12


def _ipv4(seq: int, payload: int, flags: int = ACK, options: bytes = b"") -> bytes:
    ihl = (20 + len(options)) // 4
    tcp = struct.pack("!HHIIBB", 1883, 40000, seq, 0, 5 << 4, flags) + b"\0" * 6
    total = ihl * 4 + len(tcp) + payload
    ip = struct.pack("!BBH4xBB2x4s4s", 0x40 | ihl, 0, total, 64, 6, b"\x7f\0\0\1", b"\x7f\0\0\1")
    return ip + options + tcp


def test_segments_are_read_from_their_headers() -> None:
    assert segment(socket.AF_INET, _ipv4(7, 33)) == (ACK, 7, 33)
    assert segment(socket.AF_INET, _ipv4(7, 33, options=b"\1" * 8)) == (ACK, 7, 33)
    assert segment(socket.AF_INET, _ipv4(7, 0, SYN | ACK)) == (SYN | ACK, 7, 0)
    assert segment(socket.AF_INET, _ipv4(7, 33)[:30]) is None  # cut: not whole enough
    tcp = struct.pack("!HHIIBB", 1883, 40000, 99, 0, 8 << 4, ACK) + b"\0" * 6
    ip6 = struct.pack("!IHBB16s16s", 6 << 28, 32 + 12, 6, 64, b"\0" * 16, b"\0" * 16)
    assert segment(socket.AF_INET6, ip6 + tcp) == (ACK, 99, 12)


def test_the_filter_jumps_only_forward_to_its_end() -> None:
    for family, remote in ((socket.AF_INET, ("127.0.0.1", 1883)), (socket.AF_INET6, ("::1", 1883))):
        prog = arrivals.bpf_program(family, remote, 40000)
        assert prog[-1] == (arrivals._RET, 0, 0, 0) and prog[-2] == (arrivals._RET, 0, 0, arrivals.SNAP)
        for i, (code, jt, jf, _k) in enumerate(prog):
            if code in (arrivals._JEQ, arrivals._JSET):
                assert i + 1 + max(jt, jf) <= len(prog) - 1


# -- a real ring on a loopback connection ------------------------------------------
def _ring_or_skip(family: int = socket.AF_INET):
    probe = open_ring(family, ("127.0.0.1", 9) if family == socket.AF_INET else ("::1", 9), 9)
    if probe is None:
        pytest.skip("no packet ring here (needs CAP_NET_RAW)")
    probe.close()


@pytest.fixture
def connection() -> Iterator:
    """A loopback TCP connection whose incoming side is watched: (ring,
    client socket, server socket sending to it)."""
    _ring_or_skip()
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    client = socket.socket()
    client.bind(("127.0.0.1", 0))
    ring = open_ring(socket.AF_INET, server.getsockname(), client.getsockname()[1])
    assert ring is not None
    client.connect(server.getsockname())
    peer, _ = server.accept()
    peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        yield ring, client, peer
    finally:
        ring.close()
        for s in (client, peer, server):
            s.close()


def test_each_segment_is_marked_by_its_own_arrival(connection) -> None:
    """Sends 5 ms apart: one mark each, at the stream offset its bytes
    reach, stamped after it was sent (on the caller's monotonic clock) and
    before the take; nothing read from the socket meanwhile."""
    ring, _client, peer = connection
    sent = []
    for n in range(1, 6):
        before = time.monotonic()
        peer.send(b"m" * 100)
        sent.append(before)
        time.sleep(0.005)
    time.sleep(0.02)
    marks = ring.take(time.monotonic() - time.time())
    taken = time.monotonic()
    assert ring.synced
    assert [covered for _, covered in marks] == [100, 200, 300, 400, 500]
    for (at, _), before in zip(marks, sent):
        assert before - 0.001 <= at <= taken
    assert [at for at, _ in marks] == sorted(at for at, _ in marks)
    assert ring.take(0.0) == []  # each segment once


def test_only_the_watched_connection_is_seen(connection) -> None:
    ring, client, peer = connection
    other = socket.create_connection(client.getpeername())
    try:
        other.send(b"x" * 50)  # to the same server, another port
        peer.getsockname()
        time.sleep(0.02)
        client.send(b"up")  # our own outgoing segments are not received ones
        time.sleep(0.02)
        assert ring.take(0.0) == []
        peer.send(b"y" * 7)
        time.sleep(0.02)
        assert [c for _, c in ring.take(0.0)] == [7]
    finally:
        other.close()


def test_a_full_ring_drops_counts_and_never_marks_past_the_gap(connection) -> None:
    """More segments than the ring holds before a take: the kernel drops
    the rest (counted); no mark claims bytes after a dropped segment until
    the reader says it read them (skip_to), then marks go on in order."""
    ring, client, peer = connection
    n = 2 * arrivals.FRAMES + 200  # twice the ring: drops even if some sends merge
    for _ in range(n):
        peer.send(b"z" * 10)
        client.recv(100)  # drained as it comes: the window stays open, no merging
    time.sleep(0.02)
    marks = ring.take(0.0)
    assert ring.dropped > 0
    assert marks and max(c for _, c in marks) <= arrivals.FRAMES * 10
    ring.coverage.skip_to(n * 10)
    peer.send(b"w" * 3)
    time.sleep(0.02)
    assert [c for _, c in ring.take(0.0)] == [n * 10 + 3]


def test_an_ipv6_connection_is_watched_as_well() -> None:
    """The same on ::1: the filter's IPv6 half (addresses in four words,
    the ports right after the fixed header)."""
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    _ring_or_skip(socket.AF_INET6)
    server = socket.socket(socket.AF_INET6)
    try:
        server.bind(("::1", 0))
    except OSError:
        server.close()
        pytest.skip("no ::1 here")
    server.listen()
    client = socket.socket(socket.AF_INET6)
    client.bind(("::1", 0))
    ring = open_ring(socket.AF_INET6, server.getsockname(), client.getsockname()[1])
    assert ring is not None
    try:
        client.connect(server.getsockname())
        peer, _ = server.accept()
        peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer.send(b"a" * 30)
        time.sleep(0.01)
        peer.send(b"b" * 12)
        time.sleep(0.02)
        assert [c for _, c in ring.take(0.0)] == [30, 42]
        assert ring.synced
        peer.close()
    finally:
        ring.close()
        client.close()
        server.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to another user")
def test_without_cap_net_raw_there_is_no_ring_and_no_error() -> None:
    """The agent as a user without CAP_NET_RAW: open_ring says None (the
    tap looks instead), it raises nothing."""
    code = ("import ctypes, os, socket\n"  # (imported first: the user may not read them)
            "from candiag.sources.arrivals import open_ring\n"
            "os.setgid(65534); os.setuid(65534)\n"
            "print(open_ring(socket.AF_INET, ('127.0.0.1', 1883), 40000))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None"
