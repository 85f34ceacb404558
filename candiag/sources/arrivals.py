"""When each byte of one TCP connection arrived, told by the kernel: the
MQTT tap's stamps without waking to look.

TCP hands a reader bytes, not messages, and no time per message: the
kernel merges what waits in a socket and keeps one stamp, the newest
(``SO_TIMESTAMPNS`` on the tap's socket gave 15 messages sent 7 ms apart
one time). So the tap looked at its socket every 50 ms (``FIONREAD``) to
know by when each message had come: 20 wake-ups a second at the robot's
~200 messages/s, half of the tap's CPU.

:class:`ArrivalRing` asks the kernel instead. A packet socket
(``AF_PACKET``, ``SOCK_DGRAM``, bound to IPv4 or IPv6 on every interface,
so only packets received, never sent) with a classic BPF filter that keeps
the headers of exactly one connection's incoming segments (the broker's
address and port to the tap's port) and a memory-mapped receive ring
(``PACKET_RX_RING``, ``TPACKET_V2``): the kernel writes each segment's
headers with its arrival time into the ring as it passes, and the reader
walks the ring when it reads the socket, with no system call and no
wake-up. Each segment becomes a mark: (its arrival on the caller's clock,
the stream offset up to which bytes had arrived by then), the marks the
tap's reads already stamp messages by (``MqttTap._read``).

It needs ``CAP_NET_RAW`` (the agent on a robot runs as root: it restarts
services and CAN interfaces); without it, or where the connection's
packets are not seen as sent (a NAT between, a broker reached through a
proxy), :func:`open_ring` returns None or the ring stays unsynced, and the
tap looks as before. Only headers are kept (at most :data:`SNAP` bytes of
each segment), never a payload, and only of the tap's own connection.

The ring holds :data:`FRAMES` segments: some 5 s of the robot's traffic
between two reads 200 ms apart. Segments that find it full are dropped by
the kernel and counted (:attr:`ArrivalRing.dropped`); the bytes they
brought are then stamped by the next segment after them, or by the read
(at most a batch late), never early.
"""

from __future__ import annotations

import logging
import mmap
import socket
import struct

logger = logging.getLogger(__name__)

SOL_PACKET = 263
PACKET_RX_RING = 5
PACKET_STATISTICS = 6
PACKET_VERSION = 10
TPACKET_V2 = 1
SO_ATTACH_FILTER = 26
ETH_P_IP = 0x0800
ETH_P_IPV6 = 0x86DD
TP_STATUS_KERNEL, TP_STATUS_USER = 0, 1

#: bytes kept of each segment: the IPv4 header without options (20) or
#: IPv6's (40), and TCP's first 14 (ports, sequence, data offset, flags)
SNAP = 64
#: a frame of the ring: TPACKET2's header and the address (80 bytes) and
#: SNAP, 16-aligned; 28 to a page, the rest of each page unused
FRAME_SIZE = 144
BLOCK_SIZE = 4096
BLOCKS = 36
_PER_BLOCK = BLOCK_SIZE // FRAME_SIZE
FRAMES = BLOCKS * _PER_BLOCK  # 1,008
#: where each frame begins in the ring
_AT = tuple(i // _PER_BLOCK * BLOCK_SIZE + i % _PER_BLOCK * FRAME_SIZE for i in range(FRAMES))
TP_STATUS_LOSING = 0x4

# struct tpacket2_hdr: status, len, snaplen, mac, net, sec, nsec, ...
_HDR = struct.Struct("=IIIHHII")
_STATUS = struct.Struct("=I")
_SEQ = struct.Struct("!I")
#: an IPv4 header without options and TCP's first 14 bytes: version and
#: header length, total length, sequence number, data offset, flags
_V4 = struct.Struct("!BxH20xI4xBB")
_LEN = struct.Struct("!H")
_STATS = struct.Struct("=II")  # struct tpacket_stats: packets, drops
_SYN, _ACK = 0x02, 0x10
_MOD = 1 << 32
_HALF = 1 << 31


# -- classic BPF ---------------------------------------------------------------------
def _insn(code: int, jt: int, jf: int, k: int) -> bytes:
    return struct.pack("=HBBI", code, jt, jf, k)


_LD_B, _LD_H, _LD_W, _LD_H_IND = 0x30, 0x28, 0x20, 0x48
_LDX_MSH, _JEQ, _JSET, _RET = 0xB1, 0x15, 0x45, 0x06


def bpf_program(family: int, remote: tuple[str, int], local_port: int) -> list[tuple[int, int, int, int]]:
    """The filter: TCP segments from ``remote`` (address, port) to
    ``local_port``, cut to :data:`SNAP` bytes; nothing else (IPv4
    fragments past the first and IPv6 with extension headers included:
    the tap's broker sends neither). Each instruction (code, jt, jf, k);
    a jump's targets are relative, the last instruction drops."""
    address, port = remote[0], remote[1]
    prog: list[tuple[int, int, int, int]] = []
    checks: list[tuple[int, int, int]] = []  # (load code, offset, value): all must match
    if family == socket.AF_INET:
        checks.append((_LD_B, 9, socket.IPPROTO_TCP))
        checks.append((_LD_W, 12, int.from_bytes(socket.inet_pton(family, address), "big")))
    else:
        checks.append((_LD_B, 6, socket.IPPROTO_TCP))
        raw = socket.inet_pton(family, address)
        checks += [(_LD_W, 8 + 4 * i, int.from_bytes(raw[4 * i:4 * i + 4], "big")) for i in range(4)]
    for code, offset, value in checks:
        prog.append((code, 0, 0, offset))
        prog.append((_JEQ, 0, 0xFF, value))  # jf patched below: to the drop
    if family == socket.AF_INET:
        prog.append((_LD_H, 0, 0, 6))
        prog.append((_JSET, 0xFF, 0, 0x1FFF))  # a later fragment: drop
        prog.append((_LDX_MSH, 0, 0, 0))  # X = the IPv4 header's length
        prog.append((_LD_H_IND, 0, 0, 0))
        prog.append((_JEQ, 0, 0xFF, port))
        prog.append((_LD_H_IND, 0, 0, 2))
        prog.append((_JEQ, 0, 0xFF, local_port))
    else:
        prog.append((_LD_H, 0, 0, 40))
        prog.append((_JEQ, 0, 0xFF, port))
        prog.append((_LD_H, 0, 0, 42))
        prog.append((_JEQ, 0, 0xFF, local_port))
    prog.append((_RET, 0, 0, SNAP))
    prog.append((_RET, 0, 0, 0))
    drop = len(prog) - 1
    out = []
    for i, (code, jt, jf, k) in enumerate(prog):
        to_drop = drop - i - 1
        out.append((code, to_drop if jt == 0xFF else jt, to_drop if jf == 0xFF else jf, k))
    return out


def segment(family: int, packet: bytes | memoryview) -> tuple[int, int, int] | None:
    """(TCP flags, sequence number, payload bytes) of an IPv4 or IPv6
    packet's first :data:`SNAP` bytes; None when it is not one whole
    enough to tell."""
    if family == socket.AF_INET:
        if len(packet) < 20:
            return None
        ihl = (packet[0] & 0x0F) * 4
        total = _LEN.unpack_from(packet, 2)[0]
        tcp = ihl
        length = total - ihl
    else:
        if len(packet) < 40:
            return None
        tcp = 40
        length = _LEN.unpack_from(packet, 4)[0]
    if len(packet) < tcp + 14:
        return None
    doff = (packet[tcp + 12] >> 4) * 4
    payload = length - doff
    if doff < 20 or payload < 0:
        return None
    return packet[tcp + 13], _SEQ.unpack_from(packet, tcp + 4)[0], payload


class Coverage:
    """Stream offsets from sequence numbers: how far the bytes had come in
    order by each segment. Unsynced until the broker's SYN-ACK (its initial
    sequence number) is seen; a segment after a gap (one the ring dropped,
    or one lost and sent again) covers nothing until the gap is filled:
    the mark of the segment that fills it covers both, so no byte is ever
    stamped before it arrived."""

    def __init__(self) -> None:
        self.isn: int | None = None
        #: bytes that had come in order by the last segment seen
        self.covered = 0
        self._ahead: list[tuple[int, int]] = []  # segments after a gap: (start, end)

    def add(self, flags: int, seq: int, payload: int) -> int | None:
        """The stream offset covered after this segment, when it moved."""
        isn = self.isn
        if isn is not None and payload > 0 and not flags & _SYN \
                and (seq - isn - 1 - self.covered) % _MOD == 0:  # the usual one: next in order
            self.covered += payload
            return self.fill() if self._ahead else self.covered
        if flags & _SYN:
            if flags & _ACK and self.isn is None:
                self.isn = seq
            return None
        if self.isn is None or payload <= 0:
            return None
        rel = (seq - self.isn - 1) % _MOD
        delta = (rel - self.covered % _MOD) % _MOD
        if delta >= _HALF:
            delta -= _MOD  # before the covered end: a retransmission
        start = self.covered + delta
        end = start + payload
        if end <= self.covered:
            return None
        if start > self.covered:
            if len(self._ahead) < 64:
                self._ahead.append((start, end))
            return None
        self.covered = end
        return self.fill() if self._ahead else end

    def skip_to(self, received: int) -> None:
        """The reader has read up to ``received``: those bytes had all come,
        whatever the ring saw (a segment it dropped, or one read before the
        ring showed it). What they cover gets no mark; what follows is in
        order again."""
        if received > self.covered:
            self.covered = received
            if self._ahead:
                self.fill()  # (what is left starts past the covered end)

    def fill(self) -> int:
        """Take in the segments after a gap that the covered end reached."""
        ahead = self._ahead
        ahead.sort()
        while ahead and ahead[0][0] <= self.covered:
            self.covered = max(self.covered, ahead.pop(0)[1])
        return self.covered


class ArrivalRing:
    """The arrivals of one connection's incoming segments (see the module's
    docstring); made by :func:`open_ring` before the connection is."""

    def __init__(self, sock: socket.socket, ring: mmap.mmap, family: int) -> None:
        self._sock = sock
        self._ring = ring
        self.family = family
        self.coverage = Coverage()
        self._next = 0
        self._last_wall = 0.0
        #: segments the ring had no room for (the kernel's count)
        self.dropped = 0
        #: segments read from the ring
        self.segments = 0

    @property
    def synced(self) -> bool:
        """The broker's SYN-ACK was seen: offsets can be told."""
        return self.coverage.isn is not None

    def take(self, offset: float) -> list[tuple[float, int]]:
        """The marks of the segments that came since the last take: (arrival
        on the caller's clock, stream offset covered by then), oldest first.
        ``offset``: the caller's clock minus the wall clock (the kernel
        stamps with CLOCK_REALTIME)."""
        ring, hdr, status, frame_at = self._ring, _HDR.unpack_from, _STATUS.pack_into, _AT
        v4 = _V4.unpack_from if self.family == socket.AF_INET else None
        add, family = self.coverage.add, self.family
        marks: list[tuple[float, int]] = []
        i = self._next
        last = self._last_wall
        losing = 0
        taken = 0
        while True:
            at = frame_at[i]
            st, _len, snaplen, _mac, net, sec, nsec = hdr(ring, at)
            if not st & TP_STATUS_USER:
                break
            losing |= st & TP_STATUS_LOSING
            covered = None
            if v4 is not None and snaplen >= 34 and ring[at + net] == 0x45:
                # IPv4 without options, the usual segment: one unpack, no slice
                _vihl, total, seq, doff, flags = v4(ring, at + net)
                if doff >= 0x50:  # (a data offset of 5 words at least, as segment() asks)
                    covered = add(flags, seq, total - 20 - (doff >> 4) * 4)
            else:
                seg = segment(family, ring[at + net:at + net + snaplen])
                if seg is not None:
                    covered = add(*seg)
            status(ring, at, TP_STATUS_KERNEL)
            i = i + 1 if i + 1 < FRAMES else 0
            taken += 1
            if covered is None:
                continue
            wall = sec + nsec * 1e-9
            if wall < last:  # never before the mark before it (a clock step back)
                wall = last
            last = wall
            marks.append((wall + offset, covered))
        self._next, self._last_wall = i, last
        self.segments += taken
        if losing or taken >= FRAMES:  # dropped before one of these, or full: how many
            self._count_drops()
        return marks

    def _count_drops(self) -> None:
        try:
            _packets, drops = _STATS.unpack(self._sock.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8))
        except OSError as exc:  # (the drops go uncounted; the marks stay right: see Coverage)
            logger.debug("arrival ring: no statistics: error=%s", exc)
            return
        if drops:
            self.dropped += drops
            logger.debug("arrival ring full: segments dropped=%d", drops)

    def close(self) -> None:
        try:
            self._ring.close()
        except (BufferError, ValueError) as exc:  # (the socket's close unmaps it with the process)
            logger.debug("arrival ring: not unmapped: error=%s", exc)
        self._sock.close()


def open_ring(family: int, remote: tuple, local_port: int) -> ArrivalRing | None:
    """An :class:`ArrivalRing` for the connection from ``remote`` (the
    broker's address as ``connect`` takes it) to ``local_port``, or None
    where the system does not give one (no ``CAP_NET_RAW``, no packet
    sockets, no memory for the ring): the caller looks instead."""
    if family not in (socket.AF_INET, socket.AF_INET6) or not hasattr(socket, "AF_PACKET"):
        return None
    proto = ETH_P_IP if family == socket.AF_INET else ETH_P_IPV6
    try:
        sock = socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM, socket.htons(proto))
    except OSError as exc:  # EPERM: no CAP_NET_RAW
        logger.debug("no arrival ring: error=%s", exc)
        return None
    try:
        prog = b"".join(_insn(*insn) for insn in bpf_program(family, remote, local_port))
        import ctypes

        buf = ctypes.create_string_buffer(prog)
        fprog = struct.pack("@HP", len(prog) // 8, ctypes.addressof(buf))
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
        sock.setblocking(False)
        while True:  # what came before the filter: none of it is ours
            try:
                sock.recv(1)
            except BlockingIOError:
                break
        sock.setsockopt(SOL_PACKET, PACKET_VERSION, TPACKET_V2)
        sock.setsockopt(SOL_PACKET, PACKET_RX_RING,
                        struct.pack("=IIII", BLOCK_SIZE, BLOCKS, FRAME_SIZE, FRAMES))
        ring = mmap.mmap(sock.fileno(), BLOCK_SIZE * BLOCKS, mmap.MAP_SHARED,
                         mmap.PROT_READ | mmap.PROT_WRITE)
    except (OSError, ImportError, ValueError) as exc:
        logger.debug("no arrival ring: error=%s", exc)
        sock.close()
        return None
    return ArrivalRing(sock, ring, family)
