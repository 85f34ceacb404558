"""One emulated CANopen device (CiA 301) on canopen's LocalNode.

canopen's :class:`~canopen.LocalNode` gives the object dictionary (from an
EDS file), its value store and the SDO server. Everything else is done
here, because LocalNode gets it wrong or lacks it (see
``notes/python-can-and-canopen.md``): NMT commands and resets, boot-up,
the heartbeat producer, gating by NMT state, SYNC, TPDOs and RPDOs, EMCY,
and the fault switches (:mod:`candiag.emulate.faults`).

The node talks to the bus through a :class:`FramePort` (one ``send``) and
is fed frames with :meth:`EmulatedNode.on_frame`, so it runs without a bus
in tests; :class:`candiag.emulate.network.EmulatedNetwork` wires nodes to a
python-can Bus. Its timers are :class:`~candiag.emulate.timers.Timers` on
an injectable clock.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from functools import partial
from pathlib import Path
from typing import Callable, Protocol

import canopen
from canopen.sdo import SdoAbortedError

from candiag.model.types import NMTState

from . import pdo
from .dictionary import Dictionary
from .faults import Faults
from .nmt import TARGET_STATE, NMTCommand, Service, allowed, parse_command
from .timers import Clock, Timers

logger = logging.getLogger(__name__)

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE, HEARTBEAT_BASE, SDO_RX_BASE = 0x080, 0x700, 0x600

HEARTBEAT_TIME = 0x1017
ERROR_REGISTER = 0x1001
EMCY_COB_ID = 0x1014

#: EMCY codes the node raises by itself (CiA 301).
EMCY_PDO_LENGTH = 0x8210
#: Error register bits: generic error, communication error.
ERR_GENERIC, ERR_COMMUNICATION = 0x01, 0x10

#: Called at each SYNC in operational, before the TPDOs are sampled, with
#: the node and the time: the device's own behaviour (see ``devices``).
Behaviour = Callable[["EmulatedNode", float], None]


class FramePort(Protocol):
    """Where an emulated node's frames go."""

    def send(self, cob_id: int, data: bytes) -> None: ...


class _SdoPort:
    """The one Network method canopen's SdoServer calls."""

    def __init__(self, send: Callable[[int, bytes], None]) -> None:
        self._send = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send(can_id, bytes(data))


class EmulatedNode:
    """A CiA 301 device: boot-up and pre-operational on power-on, NMT
    (addressed and broadcast), heartbeat per 0x1017, SDO in pre-operational
    and operational, PDOs in operational only, EMCY, fault switches.

    ``heartbeat_ms`` (optional) is the device's stored 0x1017: its value
    after power-on and after every reset, instead of the EDS default.
    """

    def __init__(
        self,
        name: str,
        node_id: int,
        eds: str | Path,
        port: FramePort,
        *,
        heartbeat_ms: int | None = None,
        clock: Clock = time.monotonic,
        behaviour: Behaviour | None = None,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id must be 1..127, got {node_id}")
        self.name = name
        self.node_id = node_id
        self._port = port
        self._clock = clock
        self._behaviour = behaviour
        self._lock = threading.RLock()
        stored = {} if heartbeat_ms is None else {(HEARTBEAT_TIME, 0): heartbeat_ms}
        self._dict = Dictionary(node_id, eds, self._after_write, stored)
        self._dict.sdo.network = _SdoPort(self._send)  # type: ignore[assignment]
        self.faults = Faults(self._fault_changed)
        self.timers = Timers(clock, name=f"emulate-{name}")
        self._state = NMTState.BOOTUP
        self._sync_counts: dict[int, int] = {}
        self._last_tpdo: dict[int, bytes] = {}
        self._pending_rpdo: dict[int, bytes] = {}
        self._rx_cache: frozenset[int] | None = None
        self._guard_toggle = 0  # the toggle bit of the next node guard reply

    def __repr__(self) -> str:
        return f"<EmulatedNode {self.name} node_id={self.node_id} state={self._state.value}>"

    # -- life cycle ---------------------------------------------------------------
    def start(self) -> None:
        """Start the timer thread and power on (boot-up, pre-operational)."""
        self.timers.start()
        self.power_on()
        self._arm_babble()

    def stop(self) -> None:
        """Power off: every timer cancelled, the timer thread joined."""
        with self._lock:
            self.timers.cancel_prefix("")
            self._state = NMTState.BOOTUP
        self.timers.stop()
        logger.info("stopped: node=%s node_id=%d", self.name, self.node_id)

    def power_on(self) -> None:
        self._boot("power_on", communication_only=False)

    def power_cycle(self) -> None:
        """Off and on again: like reset node, whatever the fault switches
        (a silent node stays silent: it reboots unheard)."""
        self._boot("power_cycle", communication_only=False)

    # -- what the node is -------------------------------------------------------------
    @property
    def state(self) -> NMTState:
        return self._state

    @property
    def local_node(self) -> canopen.LocalNode:
        """canopen's LocalNode underneath (object dictionary, SDO server)."""
        return self._dict

    @property
    def heartbeat_ms(self) -> int:
        return self._dict.read_int(HEARTBEAT_TIME, 0) or 0

    @property
    def emcy_cob_id(self) -> int:
        raw = self._dict.read_int(EMCY_COB_ID, 0)
        return EMCY_BASE + self.node_id if raw is None else raw & 0x7FF

    def get_value(self, index: int, subindex: int = 0) -> object:
        """An object's current value, decoded."""
        with self._lock:
            return self._dict.value(index, subindex)

    def set_value(self, index: int, subindex: int, value: object) -> None:
        """Set an object as the device's application does (read-only objects
        too). An event-driven TPDO that maps it is sent if its data changed."""
        with self._lock:
            self._dict.set_data(index, subindex, self._dict.encode(index, subindex, value))

    # -- frames in ------------------------------------------------------------------------
    def on_frame(self, cob_id: int, data: bytes) -> None:
        """Handle one received standard frame (every frame on the bus comes
        here; the node picks its own)."""
        if self.faults.silent or cob_id not in self._rx_cob_ids():
            return
        with self._lock:
            if self._state is NMTState.BOOTUP:
                return  # not powered on
            if cob_id == NMT_COB_ID:
                self._on_nmt(data)
            elif cob_id == SYNC_COB_ID and len(data) <= 1:
                self._on_sync()
            elif cob_id == SDO_RX_BASE + self.node_id:
                if allowed(self._state, Service.SDO):
                    self._dict.sdo.on_request(cob_id, bytearray(data), 0.0)
            elif allowed(self._state, Service.PDO):
                for config in self._rpdos():
                    if config.valid and config.cob_id == cob_id:
                        self._on_rpdo(config, data)

    def on_remote(self, cob_id: int) -> None:
        """A received standard remote frame: a node guard request on
        0x700+id is answered with the NMT state and the toggle bit, which
        alternates from reply to reply and starts at 0 after a boot
        (CiA 301), in every state once booted."""
        if self.faults.silent or cob_id != HEARTBEAT_BASE + self.node_id:
            return
        with self._lock:
            if self._state is NMTState.BOOTUP:
                return
            self._send(cob_id, bytes(((self._guard_toggle << 7) | self._state.code,)))
            self._guard_toggle ^= 1

    def _on_nmt(self, data: bytes) -> None:
        command = parse_command(data, self.node_id)
        if command is None:
            return
        if self.faults.nmt_ignored:
            logger.debug("nmt ignored: node=%s command=%s", self.name, command.name)
            return
        if command is NMTCommand.RESET_NODE:
            self.faults.mute(False)  # the reset reinitialises the CAN controller
            self._boot("reset_node", communication_only=False)
        elif command is NMTCommand.RESET_COMMUNICATION:
            self.faults.mute(False)
            self._boot("reset_communication", communication_only=True)
        else:
            self._set_state(TARGET_STATE[command])

    def _on_sync(self) -> None:
        if self._state is not NMTState.OPERATIONAL:
            return
        for number in sorted(self._pending_rpdo):
            config = self._rpdo(number)
            if config is not None:
                self._apply_rpdo(config, self._pending_rpdo[number])
        self._pending_rpdo.clear()
        if self._behaviour is not None:
            self._behaviour(self, self._clock())
        for config in self._tpdos():
            if not (config.valid and config.synchronous):
                continue
            if config.cyclic_sync:
                count = self._sync_counts.get(config.number, 0) + 1
                if count >= config.transmission_type:
                    count = 0
                    self._transmit_tpdo(config)
                self._sync_counts[config.number] = count
            elif self._payload(config) != self._last_tpdo.get(config.number):
                self._transmit_tpdo(config)  # acyclic synchronous: on change

    def _on_rpdo(self, config: pdo.PdoConfig, data: bytes) -> None:
        if len(data) < config.length:
            logger.info(
                "rpdo length error: node=%s node_id=%d rpdo=%d dlc=%d expected=%d",
                self.name, self.node_id, config.number, len(data), config.length,
            )
            self.raise_emcy(EMCY_PDO_LENGTH, ERR_GENERIC | ERR_COMMUNICATION)
            return
        if config.synchronous:
            self._pending_rpdo[config.number] = bytes(data)
        else:
            self._apply_rpdo(config, data)

    def _apply_rpdo(self, config: pdo.PdoConfig, data: bytes) -> None:
        for obj, raw in pdo.unpack(config, data[: config.length]):
            try:
                size = self._dict.byte_size(obj.index, obj.subindex)
                self._dict.set_data(obj.index, obj.subindex, raw.to_bytes(size, "little"))
            except (SdoAbortedError, KeyError, OverflowError) as exc:
                logger.warning(
                    "rpdo mapping broken: node=%s rpdo=%d index=0x%04X sub=%d error=%s",
                    self.name, config.number, obj.index, obj.subindex, exc,
                )

    # -- NMT states and boot ---------------------------------------------------------------
    def fall_to(self, state: NMTState) -> None:
        """Fault: change the NMT state by itself (an NMT command from the
        master undoes it)."""
        if state is NMTState.BOOTUP:
            raise ValueError("a node falls to pre_operational, operational or stopped; use power_cycle to reboot")
        logger.info("fault: node=%s node_id=%d fault=fall_to state=%s", self.name, self.node_id, state.value)
        with self._lock:
            self._set_state(state)

    def _boot(self, reason: str, *, communication_only: bool) -> None:
        with self._lock:
            self._dict.reset(communication_only)
            self._rx_cache = None
            self._sync_counts.clear()
            self._last_tpdo.clear()
            self._pending_rpdo.clear()
            self._guard_toggle = 0
            self.timers.cancel("heartbeat")
            self.timers.cancel_prefix("tpdo")
            self._state = NMTState.BOOTUP
            logger.info("boot: node=%s node_id=%d reason=%s", self.name, self.node_id, reason)
            self._send(HEARTBEAT_BASE + self.node_id, b"\x00")
            self._set_state(NMTState.PRE_OPERATIONAL)
            self._arm_heartbeat()

    def _set_state(self, new: NMTState) -> None:
        old = self._state
        if new is old:
            return
        self._state = new
        logger.info("nmt: node=%s node_id=%d state=%s", self.name, self.node_id, new.value)
        if NMTState.OPERATIONAL in (old, new):
            self._sync_counts.clear()
            self._pending_rpdo.clear()
            self._arm_event_timers()
        if new is NMTState.OPERATIONAL:
            for config in self._tpdos():
                if config.valid and config.event_driven:
                    self._transmit_tpdo(config)

    # -- heartbeat -------------------------------------------------------------------------
    def _arm_heartbeat(self) -> None:
        period_ms = self.heartbeat_ms
        if period_ms <= 0:
            self.timers.cancel("heartbeat")
        else:
            self.timers.every("heartbeat", period_ms / 1000.0, self._heartbeat)
        logger.info("heartbeat: node=%s node_id=%d period_ms=%d", self.name, self.node_id, period_ms)

    def _heartbeat(self) -> None:
        state = self._state
        if self.faults.heartbeat_off or not allowed(state, Service.HEARTBEAT):
            return
        self._send(HEARTBEAT_BASE + self.node_id, bytes((state.code,)))

    # -- TPDOs --------------------------------------------------------------------------------
    def _arm_event_timers(self) -> None:
        self.timers.cancel_prefix("tpdo")
        if self._state is not NMTState.OPERATIONAL:
            return
        for config in self._tpdos():
            if config.valid and config.event_driven and config.event_timer_ms > 0:
                self.timers.every(
                    f"tpdo{config.number}", config.event_timer_ms / 1000.0,
                    partial(self._event_timer, config.number),
                )

    def _event_timer(self, number: int) -> None:
        with self._lock:
            if self._state is not NMTState.OPERATIONAL:
                return
            config = self._tpdo(number)
            if config is not None and config.valid and config.event_driven:
                self._transmit_tpdo(config)

    def _transmit_tpdo(self, config: pdo.PdoConfig) -> None:
        payload = self._payload(config)
        self._last_tpdo[config.number] = payload
        dlc = self.faults.tpdo_dlc(config.number)
        if dlc is not None:
            payload = (payload + bytes(8))[:dlc]
        self._send(config.cob_id, payload)

    def _payload(self, config: pdo.PdoConfig) -> bytes:
        return pdo.pack(config, self._dict.read_bytes)

    def _value_changed(self, index: int, subindex: int) -> None:
        if self._state is not NMTState.OPERATIONAL:
            return
        for config in self._tpdos():
            if not (config.valid and config.event_driven):
                continue
            if any(m.index == index and m.subindex == subindex for m in config.mapping):
                if self._payload(config) != self._last_tpdo.get(config.number):
                    self._transmit_tpdo(config)

    # -- EMCY --------------------------------------------------------------------------------
    def raise_emcy(self, code: int, register: int = ERR_GENERIC, manufacturer: bytes = b"") -> None:
        """Send an EMCY (code, error register, 5 manufacturer bytes) and set
        0x1001 to ``register``. In stopped the register is set but nothing is
        sent (CiA 301: no EMCY in stopped)."""
        if not 0 < code <= 0xFFFF:
            raise ValueError(f"EMCY code must be 0x0001..0xFFFF, got 0x{code:X} (clear_emcy resets)")
        if not 0 <= register <= 0xFF or len(manufacturer) > 5:
            raise ValueError("EMCY register is one byte and manufacturer data at most 5 bytes")
        logger.info(
            "emcy: node=%s node_id=%d code=0x%04X register=0x%02X", self.name, self.node_id, code, register
        )
        self._emcy(code, register, manufacturer)

    def clear_emcy(self) -> None:
        """Send the error-reset EMCY (code 0x0000) and clear 0x1001."""
        logger.info("emcy cleared: node=%s node_id=%d", self.name, self.node_id)
        self._emcy(0, 0, b"")

    def _emcy(self, code: int, register: int, manufacturer: bytes) -> None:
        with self._lock:
            self._dict.store(ERROR_REGISTER, 0, bytes((register,)))
            if allowed(self._state, Service.EMCY):
                self._send(self.emcy_cob_id, struct.pack("<HB5s", code, register, manufacturer))

    # -- faults ---------------------------------------------------------------------------------
    def _fault_changed(self, name: str) -> None:
        active = self.faults.active()
        logger.info(
            "fault: node=%s node_id=%d fault=%s on=%s", self.name, self.node_id, name,
            str(name in active).lower(),
        )
        if name == "babble":
            self._arm_babble()

    def _arm_babble(self) -> None:
        babble = self.faults.babbling
        if babble is None:
            self.timers.cancel("babble")
        else:
            self.timers.every("babble", 1.0 / babble.rate_hz, self._babble, first_in_s=0.0, catch_up=True)

    def _babble(self) -> None:
        babble = self.faults.babbling
        if babble is not None:
            self._send(babble.cob_id, babble.data)

    # -- object dictionary ------------------------------------------------------------------------
    def _after_write(self, index: int, subindex: int) -> None:
        if index == HEARTBEAT_TIME:
            self._arm_heartbeat()
        elif pdo.RPDO_COMM <= index < pdo.TPDO_MAP + pdo.MAX_PDOS:
            self._rx_cache = None
            self._arm_event_timers()
        elif index >= 0x2000:
            self._value_changed(index, subindex)

    def _tpdos(self) -> list[pdo.PdoConfig]:
        return self._dict.pdo_configs(transmit=True)

    def _rpdos(self) -> list[pdo.PdoConfig]:
        return self._dict.pdo_configs(transmit=False)

    def _tpdo(self, number: int) -> pdo.PdoConfig | None:
        return self._dict.pdo_config(True, number)

    def _rpdo(self, number: int) -> pdo.PdoConfig | None:
        return self._dict.pdo_config(False, number)

    def _rx_cob_ids(self) -> frozenset[int]:
        """The COB-IDs this node listens to (a cheap filter for every frame
        on the bus)."""
        found = self._rx_cache
        if found is None:
            with self._lock:
                found = frozenset(
                    {NMT_COB_ID, SYNC_COB_ID, SDO_RX_BASE + self.node_id}
                    | {c.cob_id for c in self._rpdos() if c.valid}
                )
                self._rx_cache = found
        return found

    # -- frames out ---------------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes) -> None:
        if self.faults.silent or self.faults.muted:
            return
        self._port.send(cob_id, data)
