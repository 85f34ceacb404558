"""Reading the frames that wait on a bus, without blocking: what the frame
source does after each sleep between batches (candiag.bus.source).

python-can's ``bus.recv(timeout=0)`` makes, per frame, a ``select`` of the
socket, its recv, and a chain of calls around them. On ``udp_multicast``
(the demo's bus between processes) :class:`MulticastDrain` reads the
interface's socket itself: one ``recvmsg(MSG_DONTWAIT)`` a frame on a
duplicate of the bus's own descriptor (``bus.fileno()``), stamped with the
kernel's SO_TIMESTAMPNS, as python-can's recv would stamp it. The datagram
becomes a :class:`MulticastFrame` (:func:`decode_datagram`): the attributes
python-can's ``unpack_message`` would give its Message, passed by the same
checks, in 1.6 µs of CPU instead of 2.3 (warm, the demo's frames:
benchmarks/reader.py); whatever python-can's sender would not have sent
goes to ``unpack_message`` itself. It serves only a bus
python-can would hand every frame as is (no software filters); FD frames on
a bus not opened for FD are passed over, as python-can does. Any other bus
(socketcan, virtual, a vendor's) is read with ``bus.recv(timeout=0)``
(:class:`RecvDrain`): python-can's own Message.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import struct
import sys

import can

logger = logging.getLogger(__name__)

#: SO_TIMESTAMPNS on Linux (python-can's constant; the socket module may lack it)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_unpack_timespec = _TIMESPEC.unpack
_SOL_SOCKET, _DONTWAIT = socket.SOL_SOCKET, socket.MSG_DONTWAIT
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
#: python-can's receive buffer for a udp_multicast datagram
MAX_DATAGRAM = 4096
_INF = float("inf")
_new = object.__new__
try:
    from msgpack import UnpackException as _UnpackException
    from msgpack import unpackb as _unpackb
except ImportError:  # python-can's udp_multicast needs it too: no MulticastDrain then
    _unpackb = None
    _UnpackException = ValueError
#: what a datagram that is no frame python-can's sender packs raises in
#: decode_datagram's own path (msgpack's errors, no mapping, a key missing)
_NOT_OURS = (_UnpackException, ValueError, TypeError, KeyError)


class MulticastFrame:
    """A frame read from udp_multicast: the attributes of python-can's
    ``Message`` that it carries (``is_rx`` is True, as on every frame
    python-can receives), ``data`` as bytes, not a bytearray. Slots and no
    constructor: :func:`decode_datagram` sets them."""

    __slots__ = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "channel", "dlc", "data", "is_fd", "bitrate_switch",
                 "error_state_indicator")
    is_rx = True

    def __repr__(self) -> str:
        kind = "error" if self.is_error_frame else "remote" if self.is_remote_frame else "data"
        return (f"MulticastFrame(t={self.timestamp}, id=0x{self.arbitration_id:X}, {kind}, "
                f"dlc={self.dlc}, data={self.data.hex()})")


def decode_datagram(datagram: bytes, timestamp: float) -> MulticastFrame | can.Message:
    """The frame in a udp_multicast datagram, stamped ``timestamp``: what
    ``unpack_message(datagram, replace={"timestamp": timestamp}, check=True)``
    gives, raising what it raises.

    A mapping of exactly the eleven keys python-can's ``pack_message`` sends,
    the id and ``dlc`` ints and ``data`` bytes, whose values pass ``Message._check``
    (the same tests on the same values: truth of the flags, id below 2**11
    or 2**29, DLC up to 8 or 64 and that of the data, no remote error or FD
    frame, no bitrate switch or error state indicator outside FD), becomes
    a :class:`MulticastFrame` with the values as they came (a remote frame's
    data empty, as python-can makes it). Anything else (no mapping, another
    key, a check failing, a value of another type) is python-can's own
    ``unpack_message``: its Message or its error."""
    try:
        m = _unpackb(datagram, raw=False)
        aid, ext, rtr, err = m["arbitration_id"], m["is_extended_id"], m["is_remote_frame"], \
            m["is_error_frame"]
        dlc, data, fd, brs, esi = m["dlc"], m["data"], m["is_fd"], m["bitrate_switch"], \
            m["error_state_indicator"]
        channel = m["channel"]
        if rtr:
            data = b""  # python-can takes none from a remote frame
        if (len(m) == 11 and "timestamp" in m and type(aid) is int and type(dlc) is int
                and type(data) is bytes and 0.0 <= timestamp < _INF and not (rtr and (err or fd))
                and 0 <= aid < (0x20000000 if ext else 0x800)
                and 0 <= dlc <= (64 if fd else 8) and (rtr or dlc == len(data))
                and (fd or not (brs or esi))):
            frame = _new(MulticastFrame)
            frame.timestamp, frame.arbitration_id, frame.is_extended_id = timestamp, aid, ext
            frame.is_remote_frame, frame.is_error_frame, frame.channel = rtr, err, channel
            frame.dlc, frame.data, frame.is_fd = dlc, data, fd
            frame.bitrate_switch, frame.error_state_indicator = brs, esi
            return frame
    except _NOT_OURS:  # no frame python-can's sender packs: python-can's own code judges it
        pass
    from can.interfaces.udp_multicast.utils import unpack_message

    return unpack_message(datagram, replace={"timestamp": timestamp}, check=True)


class RecvDrain:
    """One frame that waits, or None: ``bus.recv(timeout=0)``."""

    #: frames skipped as malformed (python-can's interfaces raise instead)
    malformed = 0

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def read(self) -> can.Message | None:
        return self.bus.recv(timeout=0.0)

    def wait(self, timeout: float) -> can.Message | None:
        """The next frame within ``timeout`` s, or None."""
        return self.bus.recv(timeout=timeout)

    def close(self) -> None:
        pass


class MulticastDrain:
    """One frame that waits on a udp_multicast bus, or None (see the
    module's docstring). A datagram that is no frame (another program on
    the group's port, a torn write) is counted in :attr:`malformed` and
    skipped, where python-can's recv raises and its reader would take the
    bus for lost; the first is logged at WARNING, the rest at DEBUG.
    Raises ``can.CanOperationError`` where the socket itself is wrong (a
    datagram without its stamp: SO_TIMESTAMPNS turned off)."""

    def __init__(self, bus: can.BusABC) -> None:
        if _unpackb is None:
            raise ImportError("msgpack is missing")
        self.bus = bus
        self._fd_frames = bus.protocol is can.CanProtocol.CAN_FD
        self._sock = socket.socket(fileno=os.dup(bus.fileno()))
        self._recvmsg = self._sock.recvmsg  # (bound once: read runs a frame)
        self._poll = select.poll()
        self._poll.register(self._sock, select.POLLIN)
        #: datagrams skipped that were no frame
        self.malformed = 0
        #: the kernel stamps each datagram (SO_TIMESTAMPNS, as python-can asked)
        self.stamped = bool(self._sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS))

    def read(self) -> MulticastFrame | can.Message | None:
        recvmsg = self._recvmsg
        while True:
            try:
                data, ancillary, _flags, _addr = recvmsg(MAX_DATAGRAM, _ANCILLARY, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return None
            if len(ancillary) != 1:
                raise can.CanOperationError("udp_multicast frame without its SO_TIMESTAMPNS stamp")
            level, kind, stamp = ancillary[0]
            if level != _SOL_SOCKET or kind != SO_TIMESTAMPNS:
                raise can.CanOperationError("udp_multicast frame without its SO_TIMESTAMPNS stamp")
            seconds, nanoseconds = _unpack_timespec(stamp)
            try:
                msg = decode_datagram(data, seconds + nanoseconds * 1e-9)
            except Exception as exc:  # noqa: BLE001 - what python-can's recv raises for it
                self._malformed(data, exc)
                continue
            if msg.is_fd and not self._fd_frames:
                continue  # python-can drops it on a bus not opened for FD
            return msg

    def wait(self, timeout: float) -> MulticastFrame | can.Message | None:
        """The next frame within ``timeout`` s, or None (a datagram that is
        no frame, skipped, ends the wait too)."""
        if not self._poll.poll(timeout * 1e3):
            return None
        return self.read()

    def _malformed(self, data: bytes, exc: Exception) -> None:
        self.malformed += 1
        log = logger.warning if self.malformed == 1 else logger.debug
        log("malformed datagram skipped: bus=%s bytes=%d error=%s (counted; further ones at"
            " DEBUG)", self.bus.channel_info, len(data), exc)

    def close(self) -> None:
        self._sock.close()


def drain_for(bus: can.BusABC) -> RecvDrain | MulticastDrain:
    """The cheapest exact reader of ``bus``: :class:`MulticastDrain` for a
    python-can udp_multicast bus on Linux without software filters whose
    socket stamps frames with SO_TIMESTAMPNS, else :class:`RecvDrain`."""
    if not sys.platform.startswith("linux") or not _ANCILLARY or bus.filters:
        return RecvDrain(bus)
    try:
        from can.interfaces.udp_multicast import UdpMulticastBus
    except ImportError:
        return RecvDrain(bus)
    if type(bus) is not UdpMulticastBus or bus.fileno() < 0:  # (a subclass may read otherwise)
        return RecvDrain(bus)
    try:
        drain = MulticastDrain(bus)
    except (OSError, ImportError):
        return RecvDrain(bus)
    if not drain.stamped:
        drain.close()
        return RecvDrain(bus)
    return drain
