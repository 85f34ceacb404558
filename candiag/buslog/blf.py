"""Vector's BLF, read by a reader of our own with every size bounded.
python-can's ``can/io/blf.py`` is the reference for the format (its
structs and constants are used here) and for what a frame reads as: the
same timestamps, ids, flags, DLCs and data, as :class:`~.frame.Frame`
(half the cost of a ``can.Message``, and no ``Decimal`` a frame).

- The file header, an object and an inflated container may take at most
  :data:`MAX_OBJECT` bytes, whatever their headers declare (a header
  declaring 1 GB is an error, not an allocation).
- What cannot be read is told to ``bad`` with where it is (the number of
  the file's object, a container, its byte in the file, an object's byte
  in the container) and skipped, the reading going on at the next object
  found: a container that does not inflate, an object in it whose size or
  header makes no sense, the file's objects losing their framing (read on
  at the next container header), an object cut short by the end of the
  file. Only a broken file header ends the reading (:class:`BLFError`).
- Objects read: CAN_MESSAGE, CAN_MESSAGE2, CAN_FD_MESSAGE,
  CAN_FD_MESSAGE_64, CAN_ERROR_EXT (an error frame: its class bits the id,
  its data kept); others are passed over, as python-can does. A frame
  whose id carries SocketCAN's CAN_ERR_FLAG is an error frame too (python-can
  drops the flag).
- The header's stop time is the recording's end (:attr:`BLFReader.end`).
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO, Callable, Generator, Iterator

from can.io.blf import (
    CAN_ERROR_EXT, CAN_ERROR_EXT_STRUCT, CAN_FD_MESSAGE, CAN_FD_MESSAGE_64, CAN_FD_MSG_64_STRUCT,
    CAN_FD_MSG_STRUCT, CAN_MESSAGE, CAN_MESSAGE2, CAN_MSG_EXT, CAN_MSG_STRUCT, BRS, DIR, EDL, ESI,
    FILE_HEADER_STRUCT, LOG_CONTAINER, LOG_CONTAINER_STRUCT, NO_COMPRESSION, OBJ_HEADER_BASE_STRUCT,
    OBJ_HEADER_V1_STRUCT, OBJ_HEADER_V2_STRUCT, REMOTE_FLAG, ZLIB_DEFLATE, systemtime_to_timestamp,
)

from .frame import CAN_ERR_FLAG, CAN_ERR_MASK, Frame
from .lines import CHUNK

#: python-can's writer makes containers of 128 KiB; Vector's are as small
MAX_OBJECT = 16 << 20
#: the data lengths of CAN FD's DLCs 0..15 (python-can's ``dlc2len``; 64 above)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_BASE = OBJ_HEADER_BASE_STRUCT.size
#: an object's base header and its version 1 header, read at once
_HEADER_V1 = struct.Struct(OBJ_HEADER_BASE_STRUCT.format + OBJ_HEADER_V1_STRUCT.format[1:])
_V1_END = _HEADER_V1.size
_V2_END = _BASE + OBJ_HEADER_V2_STRUCT.size
#: a CAN_MESSAGE object with a version 1 header, whole: the fast run's
_CAN_MESSAGE_V1 = struct.Struct(_HEADER_V1.format + CAN_MSG_STRUCT.format[1:])
_RUN = _CAN_MESSAGE_V1.size
#: the least body each frame object needs
_BODY = {CAN_MESSAGE: CAN_MSG_STRUCT.size, CAN_MESSAGE2: CAN_MSG_STRUCT.size,
         CAN_FD_MESSAGE: CAN_FD_MSG_STRUCT.size, CAN_FD_MESSAGE_64: CAN_FD_MSG_64_STRUCT.size,
         CAN_ERROR_EXT: CAN_ERROR_EXT_STRUCT.size}
#: an object header's flags for timestamps in 10 us (any other: in 1 ns)
_TEN_MICS = 1


class BLFError(ValueError):
    """A BLF that cannot be read on (the reading stops there)."""


def _container_header(size: int, kind: int) -> bool:
    """Whether an object's base header can be a container's."""
    return kind == LOG_CONTAINER and _BASE + LOG_CONTAINER_STRUCT.size <= size <= _BASE + MAX_OBJECT


class _Stream:
    """The file read in order, with what a search read too far put back;
    ``offset``: the byte of the file the next read starts at."""

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw
        self._back = b""
        self.offset = 0

    def read(self, size: int) -> bytes:
        if self._back:
            data, self._back = self._back[:size], self._back[size:]
            if len(data) < size:
                data += self._raw.read(size - len(data))
        else:
            data = self._raw.read(size)
        self.offset += len(data)
        return data

    def unread(self, data: bytes) -> None:
        """``data`` is read again next."""
        self._back = data + self._back
        self.offset -= len(data)

    def skip_to_container(self) -> tuple[int, bool]:
        """Reads on to the next base header that can be a container's (put
        back, to be read next) or to the end of the file, CHUNK bytes at a
        time; (the bytes passed over, whether a header was found)."""
        skipped, keep = 0, b""
        while True:
            chunk = self.read(CHUNK)
            if not chunk:
                return skipped + len(keep), False
            data = keep + chunk
            at = data.find(b"LOBJ")
            while 0 <= at <= len(data) - _BASE:
                _, _, _, size, kind = OBJ_HEADER_BASE_STRUCT.unpack_from(data, at)
                if _container_header(size, kind):
                    self.unread(data[at:])
                    return skipped + at, True
                at = data.find(b"LOBJ", at + 1)
            cut = at if at >= 0 else max(0, len(data) - _BASE + 1)  # a header may go on in the next chunk
            skipped, keep = skipped + cut, data[cut:]


class BLFReader:
    """The frames of a BLF stream, in file order; ``bad(number, text,
    reason)`` is told of each part skipped (``number``: the container's);
    ``objects`` counts the file's objects read, ``end`` is the header's stop
    time (None where the header has none)."""

    def __init__(self, raw: BinaryIO, bad: Callable[[int, str, str], None]) -> None:
        self._stream = _Stream(raw)
        self._bad = bad
        self.objects = 0
        self._cut = False  # the file ends inside an object (told once)
        data = self._stream.read(FILE_HEADER_STRUCT.size)
        try:
            header = FILE_HEADER_STRUCT.unpack(data)
        except struct.error as exc:
            raise BLFError(f"a file header cut short ({exc})") from exc
        if header[0] != b"LOGG":
            raise BLFError(f"not a BLF file: it starts with {header[0]!r}, not b'LOGG'")
        rest = header[1] - FILE_HEADER_STRUCT.size
        if not 0 <= rest <= MAX_OBJECT:
            raise BLFError(f"an object of {rest} bytes at byte {FILE_HEADER_STRUCT.size} "
                           f"(at most {MAX_OBJECT} are read)")
        self._stream.read(rest)
        self.start_timestamp = systemtime_to_timestamp(header[14:22])
        self.stop_timestamp = systemtime_to_timestamp(header[22:30])
        start, stop = self.start_timestamp, self.stop_timestamp
        self.end: float | None = stop if start and stop and stop >= start else None

    # -- the file's objects ------------------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        tail = b""
        lost = False  # the container before was skipped: look for the next object
        for number, offset, data in self._containers():
            if data is None:  # skipped: an object spanning into it is lost too
                tail, lost = b"", True
                continue
            if tail:
                data = tail + data
            tail, lost = yield from self._frames(data, number, offset, lost)
        if not self._cut and tail.find(b"LOBJ") >= 0:
            self._bad(self.objects, "", f"an object cut short at the end of the file "
                                        f"({len(tail)} bytes of it in the last container)")

    def _containers(self) -> Iterator[tuple[int, int, bytes | None]]:
        """(object number, byte in the file, its data inflated or None where
        skipped) for each container of the file. Where the file's objects
        lose their framing (no object header where one was due, a size out
        of bounds), the bytes up to the next container header are skipped."""
        stream = self._stream
        while True:
            offset = stream.offset
            data = stream.read(_BASE)
            if not data:
                return
            self.objects += 1
            number = self.objects
            if len(data) < _BASE:
                self._bad(number, "", f"an object header cut short at byte {offset} by the end of the file")
                return
            signature, _, _, size, kind = OBJ_HEADER_BASE_STRUCT.unpack(data)
            if signature != b"LOBJ" or not _BASE <= size <= _BASE + MAX_OBJECT:
                what = "no object" if signature != b"LOBJ" else f"an object of {size} bytes"
                stream.unread(data[1:])
                skipped, found = stream.skip_to_container()
                self._bad(number, "", f"{what} at byte {offset}: {1 + skipped} bytes skipped to "
                                      f"{'the next container' if found else 'the end of the file'}")
                yield number, offset, None
                continue
            body = stream.read(size - _BASE)
            padding = stream.read(size % 4)
            if len(body) < size - _BASE:
                self._cut = True
                self._bad(number, "", f"an object at byte {offset} cut short by the end of the file "
                                      f"({_BASE + len(body)} of its {size} bytes)")
            if kind != LOG_CONTAINER:
                continue
            data, unused = self._inflate(body, number, offset)
            if b"LOBJ" in unused:  # its size is wrong: the objects after its data are read on
                stream.unread(unused + padding)
            yield number, offset, data

    def _inflate(self, body: bytes, number: int, offset: int) -> tuple[bytes | None, bytes]:
        """A container's objects (None where it cannot be read), and what
        its body holds past its compressed data."""
        where = f"a container at byte {offset}"
        if len(body) < LOG_CONTAINER_STRUCT.size:
            self._bad(number, "", f"{where}: {len(body)} bytes, not even its header")
            return None, b""
        method, _ = LOG_CONTAINER_STRUCT.unpack_from(body)
        if method == NO_COMPRESSION:
            return body[LOG_CONTAINER_STRUCT.size:], b""
        if method != ZLIB_DEFLATE:
            self._bad(number, "", f"{where}: an unknown compression method {method}")
            return None, b""
        inflate = zlib.decompressobj()
        try:
            data = inflate.decompress(memoryview(body)[LOG_CONTAINER_STRUCT.size:], MAX_OBJECT)
        except zlib.error as exc:
            self._bad(number, "", f"{where}: does not inflate ({exc})")
            return None, b""
        if inflate.unconsumed_tail:
            self._bad(number, "", f"{where} inflates past {MAX_OBJECT} bytes")
            return None, b""
        return data, inflate.unused_data

    # -- the objects of a container --------------------------------------------------
    def _frames(self, data: bytes, number: int, offset: int,
                lost: bool) -> Generator[Frame, None, tuple[bytes, bool]]:
        """The frames of one container's ``data`` (after the tail of the one
        before); returns (the tail: an object going on in the next
        container, whether the next object is still to be looked for)."""
        size = len(data)
        view = memoryview(data)
        start = self.start_timestamp
        pos = 0
        slow = False  # the object at pos is not one for the fast run
        while True:
            if not (slow or lost) and size - pos >= _RUN:
                # the common case in one struct a frame: CAN_MESSAGE objects of
                # 48 bytes with a version 1 header, one after the other
                run = pos
                for (signature, _, version, obj_size, kind, flags, _, _, stamp, channel, msg_flags, dlc,
                     can_id, payload) in _CAN_MESSAGE_V1.iter_unpack(view[pos:pos + (size - pos) // _RUN * _RUN]):
                    if signature != b"LOBJ" or obj_size != _RUN or version != 1 \
                            or (kind != CAN_MESSAGE and kind != CAN_MESSAGE2):
                        break
                    frame = Frame((stamp / 100_000 if flags == _TEN_MICS else stamp / 1_000_000_000) + start,
                                  can_id & CAN_ERR_MASK, can_id >= CAN_MSG_EXT, payload[:dlc], dlc,
                                  channel - 1, None)
                    if msg_flags or can_id & CAN_ERR_FLAG:
                        _flag(frame, can_id, msg_flags & REMOTE_FLAG, not msg_flags & DIR)
                    yield frame
                    run += _RUN
                slow = run == pos
                pos = run
                continue
            if lost or data[pos:pos + 4] != b"LOBJ":
                # padding (python-can looks 8 bytes on), or a search after a broken part
                found = data.find(b"LOBJ", pos) if lost else data.find(b"LOBJ", pos, pos + 8)
                if found < 0:
                    if lost:
                        return data[max(pos, size - 3):], True
                    if pos + 8 > size:
                        return data[pos:], False
                    self._skipped(number, offset, pos, "no object where one was due")
                    lost = True
                    continue
                pos, lost, slow = found, False, False
                continue
            if pos + _V1_END > size:
                return data[pos:], False
            _, header_size, version, obj_size, kind, flags, _, _, stamp = _HEADER_V1.unpack_from(data, pos)
            end = pos + obj_size
            if obj_size < _BASE or obj_size > MAX_OBJECT:
                self._skipped(number, offset, pos, f"an object of {obj_size} bytes")
                pos, lost = pos + 4, True
                continue
            if end > size:
                return data[pos:], False
            frame = self._frame(data, pos, end, header_size, version, kind, flags, stamp, number, offset)
            if frame is not None:
                yield frame
            slow = False  # the object after it may be one for the fast run again
            pos = end

    def _frame(self, data: bytes, pos: int, end: int, header_size: int, version: int, kind: int,
               flags: int, stamp: int, number: int, offset: int) -> Frame | None:
        """The frame of the object at ``pos`` (python-can's reading of each
        kind), None for an object that is not a frame or is skipped."""
        if version == 1:
            body = pos + _V1_END
        elif version == 2:
            flags, _, _, stamp = OBJ_HEADER_V2_STRUCT.unpack_from(data, pos + _BASE)
            body = pos + _V2_END
        else:  # python-can passes over an unknown header version
            return None
        need = _BODY.get(kind)
        if need is None:  # not a frame
            if kind == LOG_CONTAINER:  # the size of the one it is in took in the next
                self._skipped(number, offset, pos, "a container inside a container")
            return None
        if body + need > end:
            self._skipped(number, offset, pos, f"an object of type {kind} of {end - pos} bytes, "
                                               f"too short for its {body - pos + need}")
            return None
        # an int divided by an int is exact, rounded once: python-can's Decimal
        timestamp = (stamp / 100_000 if flags == _TEN_MICS else stamp / 1_000_000_000) + self.start_timestamp
        remote, rx = False, True
        if kind == CAN_MESSAGE or kind == CAN_MESSAGE2:
            channel, msg_flags, dlc, can_id, payload = CAN_MSG_STRUCT.unpack_from(data, body)
            frame = Frame(timestamp, can_id & CAN_ERR_MASK, can_id >= CAN_MSG_EXT, payload[:dlc], dlc,
                          channel - 1, None)
            remote, rx = msg_flags & REMOTE_FLAG != 0, not msg_flags & DIR
        elif kind == CAN_ERROR_EXT:
            channel, _, _, _, _, dlc, _, can_id, _, payload = CAN_ERROR_EXT_STRUCT.unpack_from(data, body)
            frame = Frame(timestamp, can_id & CAN_ERR_MASK, can_id >= CAN_MSG_EXT, payload[:dlc], dlc,
                          channel - 1, None, True)
        elif kind == CAN_FD_MESSAGE:
            channel, msg_flags, dlc, can_id, _, _, fd_flags, valid, payload = \
                CAN_FD_MSG_STRUCT.unpack_from(data, body)
            frame = Frame(timestamp, can_id & CAN_ERR_MASK, can_id >= CAN_MSG_EXT, payload[:valid],
                          FD_LENGTHS[dlc] if dlc <= 15 else 64, channel - 1, None, False, False,
                          fd_flags & EDL != 0, fd_flags & BRS != 0, fd_flags & ESI != 0)
            remote, rx = msg_flags & REMOTE_FLAG != 0, not msg_flags & DIR
        else:  # CAN_FD_MESSAGE_64
            channel, dlc, valid, _, can_id, _, fd_flags, _, _, _, _, _, direction, ext_offset, _ = \
                CAN_FD_MSG_64_STRUCT.unpack_from(data, body)
            # python-can's issue 1905: valid bytes past the data field are zeros
            first = body + CAN_FD_MSG_64_STRUCT.size
            length = min(valid, (ext_offset or end - pos) - header_size - CAN_FD_MSG_64_STRUCT.size)
            payload = data[first:min(first + length, end)].ljust(valid, b"\x00")
            frame = Frame(timestamp, can_id & CAN_ERR_MASK, can_id >= CAN_MSG_EXT, payload,
                          FD_LENGTHS[dlc] if dlc <= 15 else 64, channel - 1, None, False, False,
                          fd_flags & 0x1000 != 0, fd_flags & 0x2000 != 0, fd_flags & 0x4000 != 0)
            remote, rx = fd_flags & 0x0010 != 0, not direction
        if remote or not rx or can_id & CAN_ERR_FLAG:
            _flag(frame, can_id, remote, rx)
        return frame

    def _skipped(self, number: int, offset: int, pos: int, what: str) -> None:
        self._bad(number, "", f"{what} at byte {pos} of the container at byte {offset}: skipped")


def _flag(frame: Frame, can_id: int, remote: int | bool, rx: bool) -> None:
    """What is rare: a remote frame (no data, as python-can's Message has
    none), a frame sent (not received), an error frame by SocketCAN's
    CAN_ERR_FLAG in the id."""
    if remote:
        frame.is_remote_frame = True
        frame.data = b""
    frame.is_rx = rx
    if can_id & CAN_ERR_FLAG:
        frame.is_error_frame = True
