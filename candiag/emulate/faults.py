"""Fault switches of an emulated node: each one is reversible.

The switches are flags the node reads as it works; a change is reported to
the node through ``on_change`` (it logs the change and arms or stops the
babble timer). The faults that are actions rather than states live on the
node itself: :meth:`EmulatedNode.fall_to` (drop to pre-operational or
stopped by itself; undone by an NMT command) and
:meth:`EmulatedNode.raise_emcy` (undone by :meth:`~EmulatedNode.clear_emcy`).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

#: Default rate of a babbling node, frames a second (a 1 Mbit/s bus
#: carries about 8-9k short frames a second).
BABBLE_RATE_HZ = 2000.0


@dataclass(frozen=True)
class Babble:
    cob_id: int
    rate_hz: float
    data: bytes


class Faults:
    """The switches. Faults survive NMT resets (they are the device's, not
    its configuration's); :meth:`clear` turns every one off."""

    def __init__(self, on_change: Callable[[str], None]) -> None:
        self._on_change = on_change
        self._lock = threading.Lock()
        self._silent = False
        self._muted = False
        self._heartbeat_off = False
        self._ignore_nmt = False
        self._babble: Babble | None = None
        self._tpdo_dlc: dict[int, int] = {}

    # -- read by the node -----------------------------------------------------
    @property
    def silent(self) -> bool:
        """Nothing sent, nothing answered (a powered-off device)."""
        return self._silent

    @property
    def muted(self) -> bool:
        """Nothing sent, but NMT still heard: a reset cures it."""
        return self._muted

    @property
    def heartbeat_off(self) -> bool:
        return self._heartbeat_off

    @property
    def nmt_ignored(self) -> bool:
        return self._ignore_nmt

    @property
    def babbling(self) -> Babble | None:
        return self._babble

    def tpdo_dlc(self, number: int) -> int | None:
        """The wrong DLC TPDO ``number`` is sent with, if any."""
        return self._tpdo_dlc.get(number)

    # -- the switches -----------------------------------------------------------
    def silence(self, on: bool = True) -> None:
        """Go silent like a powered-off device: nothing at all is sent
        (heartbeats, PDOs, SDO answers, babble) and every frame received is
        ignored. Off again, the node goes on where it was (no boot-up; for a
        power cycle, follow it with :meth:`EmulatedNode.power_cycle`)."""
        self._set("silent", "_silent", on)

    def mute(self, on: bool = True) -> None:
        """A transmit path that hung: nothing is sent (heartbeats, PDOs, SDO
        answers) while frames are still received; an NMT reset node or reset
        communication reinitialises the controller and clears it (the fault
        a real device shows when its CAN stack wedges)."""
        self._set("muted", "_muted", on)

    def stop_heartbeat(self, on: bool = True) -> None:
        """Stop the heartbeat only; everything else works."""
        self._set("heartbeat_off", "_heartbeat_off", on)

    def ignore_nmt(self, on: bool = True) -> None:
        """Ignore every NMT command: a node that will not come back after a
        reset (no boot-up) and cannot be started or stopped."""
        self._set("ignore_nmt", "_ignore_nmt", on)

    def babble(self, cob_id: int, rate_hz: float = BABBLE_RATE_HZ, data: bytes = bytes(8)) -> None:
        """Flood ``cob_id`` with ``data`` at ``rate_hz`` frames a second,
        whatever the NMT state (a babbling idiot)."""
        if not 0 <= cob_id <= 0x1FFFFFFF:
            raise ValueError(f"COB-ID out of range: 0x{cob_id:X}")
        if rate_hz <= 0:
            raise ValueError(f"babble rate must be positive, got {rate_hz}")
        if len(data) > 8:
            raise ValueError(f"a classic CAN frame carries at most 8 bytes, got {len(data)}")
        with self._lock:
            self._babble = Babble(cob_id, float(rate_hz), bytes(data))
        self._on_change("babble")

    def stop_babble(self) -> None:
        with self._lock:
            was = self._babble is not None
            self._babble = None
        if was:
            self._on_change("babble")

    def corrupt_tpdo_length(self, number: int, dlc: int | None) -> None:
        """Send TPDO ``number`` with ``dlc`` data bytes (cut short or padded
        with zeros) instead of its mapped length; None: correct again."""
        if dlc is not None and not 0 <= dlc <= 8:
            raise ValueError(f"DLC must be 0..8, got {dlc}")
        with self._lock:
            if dlc is None:
                self._tpdo_dlc.pop(number, None)
            else:
                self._tpdo_dlc[number] = dlc
        self._on_change(f"tpdo{number}_dlc")

    def clear(self) -> None:
        """Every switch off."""
        self.silence(False)
        self.mute(False)
        self.stop_heartbeat(False)
        self.ignore_nmt(False)
        self.stop_babble()
        for number in list(self._tpdo_dlc):
            self.corrupt_tpdo_length(number, None)

    def active(self) -> dict[str, object]:
        """The switches that are on, by name (for logs and reports)."""
        with self._lock:
            found: dict[str, object] = {}
            if self._silent:
                found["silent"] = True
            if self._muted:
                found["muted"] = True
            if self._heartbeat_off:
                found["heartbeat_off"] = True
            if self._ignore_nmt:
                found["ignore_nmt"] = True
            if self._babble is not None:
                found["babble"] = self._babble
            for number, dlc in sorted(self._tpdo_dlc.items()):
                found[f"tpdo{number}_dlc"] = dlc
            return found

    def _set(self, name: str, attr: str, on: bool) -> None:
        with self._lock:
            changed = getattr(self, attr) != on
            setattr(self, attr, bool(on))
        if changed:
            self._on_change(name)
