"""The object dictionary of an emulated node: canopen's LocalNode.

LocalNode loads the EDS, keeps the values written (``data_store``, falling
back to the EDS defaults) and serves SDO. :class:`Dictionary` adds what an
emulated device needs on top: a hook after each stored write (LocalNode's
own write callbacks run *before* the value is stored), NMT resets to the
defaults, typed reads, and the PDO configurations, cached until a write to
0x1400-0x1BFF. canopen's NMT slave is unhooked from 0x1017: the emulated
node times its heartbeat itself.
"""

from __future__ import annotations

import configparser
from pathlib import Path
from typing import Callable, Mapping

import canopen
from canopen import objectdictionary as od
from canopen.sdo import SdoAbortedError

from candiag.errors import AdapterError

from . import pdo

COMMUNICATION_AREA = range(0x1000, 0x2000)
_PDO_AREA = range(pdo.RPDO_COMM, pdo.TPDO_MAP + pdo.MAX_PDOS)


class Dictionary(canopen.LocalNode):
    """``stored`` are the device's own power-on values (index, subindex) ->
    value, kept over resets instead of the EDS defaults (the model's
    heartbeat period, say)."""

    def __init__(
        self,
        node_id: int,
        eds: str | Path,
        after_write: Callable[[int, int], None],
        stored: Mapping[tuple[int, int], object] | None = None,
    ) -> None:
        try:
            super().__init__(node_id, str(eds))
        except (OSError, ValueError, KeyError, configparser.Error) as exc:
            raise AdapterError(f"cannot load EDS {eds}: {exc}") from exc
        self._write_callbacks.remove(self.nmt.on_write)
        self._after_write = after_write
        self._stored = {key: self.encode(*key, value) for key, value in (stored or {}).items()}
        self._pdo_cache: dict[bool, list[pdo.PdoConfig]] = {}

    # -- writes -------------------------------------------------------------------------
    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        if index in _PDO_AREA:
            self._pdo_cache.clear()
        self._after_write(index, subindex)

    def store(self, index: int, subindex: int, data: bytes) -> None:
        """Store a value as the device itself does, with no hook (the error
        register, say)."""
        self.data_store.setdefault(index, {})[subindex] = bytes(data)

    def reset(self, communication_only: bool) -> None:
        """Back to the EDS defaults and the stored values: the whole
        dictionary (reset node) or 0x1000-0x1FFF only (reset communication)."""
        for index in [i for i in self.data_store if not communication_only or i in COMMUNICATION_AREA]:
            del self.data_store[index]
        for (index, subindex), data in self._stored.items():
            if not communication_only or index in COMMUNICATION_AREA:
                self.store(index, subindex, data)
        self._pdo_cache.clear()

    # -- typed access ------------------------------------------------------------------------
    def variable(self, index: int, subindex: int) -> od.ODVariable:
        """The EDS entry; KeyError if there is none."""
        entry = self.object_dictionary[index]
        if isinstance(entry, od.ODVariable):
            return entry
        return entry[subindex]

    def encode(self, index: int, subindex: int, value: object) -> bytes:
        return self.variable(index, subindex).encode_raw(value)  # type: ignore[arg-type]

    def value(self, index: int, subindex: int) -> object:
        """The current value, decoded (SdoAbortedError if it has none)."""
        return self.variable(index, subindex).decode_raw(self.get_data(index, subindex))

    def read_int(self, index: int, subindex: int) -> int | None:
        """An integer object's value; None if it is missing or not an integer."""
        try:
            value = self.value(index, subindex)
        except (KeyError, SdoAbortedError, od.ObjectDictionaryError):
            return None
        return value if isinstance(value, int) else None

    def read_bytes(self, index: int, subindex: int) -> bytes:
        """An object's raw value; empty (packed as zeros) if it is missing."""
        try:
            return self.get_data(index, subindex)
        except (KeyError, SdoAbortedError):
            return b""

    def byte_size(self, index: int, subindex: int) -> int:
        return len(self.variable(index, subindex)) // 8

    # -- PDOs -------------------------------------------------------------------------------
    def pdo_configs(self, transmit: bool) -> list[pdo.PdoConfig]:
        """Every TPDO (``transmit``) or RPDO as configured now."""
        found = self._pdo_cache.get(transmit)
        if found is None:
            found = self._pdo_cache[transmit] = pdo.read_all(self.read_int, transmit)
        return found

    def pdo_config(self, transmit: bool, number: int) -> pdo.PdoConfig | None:
        # (not ``pdo``: LocalNode's attribute of that name is canopen's PDO object)
        return next((c for c in self.pdo_configs(transmit) if c.number == number), None)
