"""PDO configuration and payloads of an emulated node (CiA 301, pure).

A PDO is read from the object dictionary each time it is used (through a
reader function), so SDO writes to 0x1400-0x1BFF take effect at once, as on
a real device. Mapped objects are packed bit by bit, little-endian.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

RPDO_COMM, RPDO_MAP = 0x1400, 0x1600
TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00
MAX_PDOS = 512

COB_NOT_VALID = 1 << 31
COB_RTR_NOT_ALLOWED = 1 << 30
COB_EXTENDED = 1 << 29

#: Transmission types (0x1400/0x1800 sub 2).
ACYCLIC_SYNC = 0
SYNC_MAX = 240
RTR_SYNC, RTR_EVENT = 252, 253
EVENT_MANUFACTURER, EVENT_PROFILE = 254, 255

#: Mapping entries with an index below this are dummy entries (data types).
_DUMMY_LIMIT = 0x0020

#: Reads an integer object; None when it does not exist.
IntReader = Callable[[int, int], "int | None"]


@dataclass(frozen=True)
class MappedObject:
    index: int
    subindex: int
    bits: int

    @property
    def is_dummy(self) -> bool:
        return self.index < _DUMMY_LIMIT

    @classmethod
    def from_entry(cls, entry: int) -> "MappedObject":
        return cls(entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF)


@dataclass(frozen=True)
class PdoConfig:
    """One PDO's communication parameters and mapping. ``number`` counts
    from 1 (TPDO1 is 0x1800/0x1A00)."""

    number: int
    cob_id: int
    valid: bool
    transmission_type: int
    inhibit_100us: int
    event_timer_ms: int
    mapping: tuple[MappedObject, ...]

    @property
    def synchronous(self) -> bool:
        """Sent on SYNC (TPDO) or applied on SYNC (RPDO)."""
        return self.transmission_type <= SYNC_MAX

    @property
    def cyclic_sync(self) -> bool:
        return 1 <= self.transmission_type <= SYNC_MAX

    @property
    def event_driven(self) -> bool:
        return self.transmission_type >= EVENT_MANUFACTURER

    @property
    def bits(self) -> int:
        return sum(m.bits for m in self.mapping)

    @property
    def length(self) -> int:
        return (self.bits + 7) // 8


def read_config(read: IntReader, comm_index: int, map_index: int, number: int) -> PdoConfig | None:
    """The PDO at ``comm_index``/``map_index`` or None if the object
    dictionary has no such PDO."""
    raw_cob = read(comm_index, 1)
    if raw_cob is None:
        return None
    extended = bool(raw_cob & COB_EXTENDED)
    cob_id = raw_cob & (0x1FFFFFFF if extended else 0x7FF)
    count = read(map_index, 0) or 0
    mapping = []
    for sub in range(1, min(count, 64) + 1):
        entry = read(map_index, sub)
        if entry:
            mapping.append(MappedObject.from_entry(entry))
    trans = read(comm_index, 2)
    return PdoConfig(
        number=number,
        cob_id=cob_id,
        valid=not raw_cob & COB_NOT_VALID,
        transmission_type=EVENT_PROFILE if trans is None else trans,
        inhibit_100us=read(comm_index, 3) or 0,
        event_timer_ms=read(comm_index, 5) or 0,
        mapping=tuple(mapping),
    )


def read_all(read: IntReader, transmit: bool) -> list[PdoConfig]:
    """Every TPDO (``transmit``) or RPDO the object dictionary defines."""
    comm, mapping = (TPDO_COMM, TPDO_MAP) if transmit else (RPDO_COMM, RPDO_MAP)
    found = []
    for n in range(MAX_PDOS):
        config = read_config(read, comm + n, mapping + n, n + 1)
        if config is not None:
            found.append(config)
        elif n >= 4:  # PDOs are numbered densely in practice; stop past the predefined four
            break
    return found


def pack(config: PdoConfig, read_bytes: Callable[[int, int], bytes]) -> bytes:
    """The TPDO payload: the mapped objects' current values, bit-packed."""
    value = 0
    offset = 0
    for obj in config.mapping:
        if not obj.is_dummy:
            raw = int.from_bytes(read_bytes(obj.index, obj.subindex), "little")
            value |= (raw & ((1 << obj.bits) - 1)) << offset
        offset += obj.bits
    return value.to_bytes(config.length, "little")


def unpack(config: PdoConfig, data: bytes) -> list[tuple[MappedObject, int]]:
    """The mapped objects' raw values in an RPDO payload (dummies left out).
    The caller checks the length first."""
    value = int.from_bytes(data, "little")
    found = []
    offset = 0
    for obj in config.mapping:
        if not obj.is_dummy:
            found.append((obj, (value >> offset) & ((1 << obj.bits) - 1)))
        offset += obj.bits
    return found
