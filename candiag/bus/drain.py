"""Reading the frames that wait on a bus, without blocking: what the frame
source does after each sleep between batches (candiag.bus.source).

python-can's ``bus.recv(timeout=0)`` makes, per frame, a ``select`` of the
socket, its recv, and a chain of calls around them. On ``udp_multicast``
(the demo's bus between processes) :class:`MulticastDrain` reads the
interface's socket itself: one ``recvmsg(MSG_DONTWAIT)`` a frame on a
duplicate of the bus's own descriptor (``bus.fileno()``), the frame decoded
by python-can's own ``unpack_message`` with the kernel's SO_TIMESTAMPNS
stamp, as python-can's recv would give it. It serves only a bus python-can
would hand every frame as is (no software filters); FD frames on a bus not
opened for FD are passed over, as python-can does. Any other bus (socketcan,
virtual, a vendor's) is read with ``bus.recv(timeout=0)``
(:class:`RecvDrain`).
"""

from __future__ import annotations

import os
import socket
import struct
import sys

import can

#: SO_TIMESTAMPNS on Linux (python-can's constant; the socket module may lack it)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
#: python-can's receive buffer for a udp_multicast datagram
MAX_DATAGRAM = 4096


class RecvDrain:
    """One frame that waits, or None: ``bus.recv(timeout=0)``."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def read(self) -> can.Message | None:
        return self.bus.recv(timeout=0.0)

    def close(self) -> None:
        pass


class MulticastDrain:
    """One frame that waits on a udp_multicast bus, or None (see the
    module's docstring). Raises ``can.CanOperationError`` where python-can's
    recv would (a datagram that is no frame, a stamp missing)."""

    def __init__(self, bus: can.BusABC) -> None:
        from can.interfaces.udp_multicast.utils import unpack_message

        self.bus = bus
        self._unpack = unpack_message
        self._fd_frames = bus.protocol is can.CanProtocol.CAN_FD
        self._sock = socket.socket(fileno=os.dup(bus.fileno()))
        #: the kernel stamps each datagram (SO_TIMESTAMPNS, as python-can asked)
        self.stamped = bool(self._sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS))

    def read(self) -> can.Message | None:
        while True:
            try:
                data, ancillary, _flags, _addr = self._sock.recvmsg(
                    MAX_DATAGRAM, _ANCILLARY, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return None
            if len(ancillary) != 1 or ancillary[0][0] != socket.SOL_SOCKET \
                    or ancillary[0][1] != SO_TIMESTAMPNS:
                raise can.CanOperationError("udp_multicast frame without its SO_TIMESTAMPNS stamp")
            seconds, nanoseconds = _TIMESPEC.unpack(ancillary[0][2])
            try:
                msg = self._unpack(data, replace={"timestamp": seconds + nanoseconds * 1e-9},
                                   check=True)
            except Exception as exc:  # noqa: BLE001 - what python-can's recv raises for it
                raise can.CanOperationError("could not unpack received message") from exc
            if msg.is_fd and not self._fd_frames:
                continue  # python-can drops it on a bus not opened for FD
            return msg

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
