"""Vector's BLF, read by python-can's :class:`can.io.BLFReader` with every
size bounded: the file header, an object and an inflated container may
take at most :data:`MAX_OBJECT` bytes, whatever their headers declare (a
header declaring 1 GB is an error, not an allocation)."""

from __future__ import annotations

import struct
import zlib
from typing import Any, BinaryIO, Iterator

from can.io.blf import (
    LOG_CONTAINER, LOG_CONTAINER_STRUCT, NO_COMPRESSION, OBJ_HEADER_BASE_STRUCT, ZLIB_DEFLATE, BLFReader,
)


#: python-can's writer makes containers of 128 KiB; Vector's are as small
MAX_OBJECT = 16 << 20


class BLFError(ValueError):
    """A BLF that cannot be read on (the reading stops there)."""


class _Bounded:
    """A binary stream whose reads are bounded by MAX_OBJECT."""

    def __init__(self, raw: BinaryIO) -> None:
        self._raw = raw
        self.offset = 0

    def read(self, size: int) -> bytes:
        if not 0 <= size <= MAX_OBJECT:
            raise BLFError(f"an object of {size} bytes at byte {self.offset} "
                           f"(at most {MAX_OBJECT} are read)")
        data = self._raw.read(size)
        self.offset += len(data)
        return data

    def close(self) -> None:
        self._raw.close()


class BoundedBLFReader(BLFReader):
    """python-can's reader, its object loop bounded; the header's stop time
    is the recording's end (``end``, None where the header has none)."""

    def __init__(self, raw: BinaryIO) -> None:
        try:
            super().__init__(_Bounded(raw))
        except struct.error as exc:
            raise BLFError(f"a file header cut short ({exc})") from exc
        self.objects = 0
        start, stop = self.start_timestamp, self.stop_timestamp
        self.end: float | None = stop if start and stop and stop >= start else None

    def __iter__(self) -> Iterator[Any]:
        header_size = OBJ_HEADER_BASE_STRUCT.size
        while True:
            offset = self.file.offset
            data = self.file.read(header_size)
            if not data:
                return
            if len(data) < header_size:
                raise BLFError(f"an object header cut short at byte {offset}")
            signature, _, _, obj_size, obj_type = OBJ_HEADER_BASE_STRUCT.unpack(data)
            if signature != b"LOBJ":
                raise BLFError(f"no object at byte {offset}")
            obj_data = self.file.read(obj_size - header_size)
            self.file.read(obj_size % 4)
            self.objects += 1
            if obj_type != LOG_CONTAINER:
                continue
            method, _ = LOG_CONTAINER_STRUCT.unpack_from(obj_data)
            container = obj_data[LOG_CONTAINER_STRUCT.size:]
            if method == ZLIB_DEFLATE:
                inflate = zlib.decompressobj()
                data = inflate.decompress(container, MAX_OBJECT)
                if inflate.unconsumed_tail:
                    raise BLFError(f"a container at byte {offset} inflates past {MAX_OBJECT} bytes")
            elif method == NO_COMPRESSION:
                data = container
            else:
                continue  # python-can skips an unknown compression too
            # python-can keeps 29 bits of a frame's id: no CAN_ERR_FLAG to look
            # for; its error frames (CAN_ERROR_EXT) keep the classes as their id
            yield from self._parse_container(data)
            if len(self._tail) > MAX_OBJECT:
                raise BLFError(f"an object spanning more than {MAX_OBJECT} bytes at byte {offset}")
