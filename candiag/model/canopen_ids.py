"""CiA 301 predefined connection set: the standard COB-IDs of a node."""

from __future__ import annotations

NMT = 0x000
SYNC = 0x080

#: Function codes a node transmits, by name: base + node_id.
TRANSMIT = {
    "emcy": 0x080,
    "tpdo1": 0x180,
    "tpdo2": 0x280,
    "tpdo3": 0x380,
    "tpdo4": 0x480,
    "sdo_tx": 0x580,
    "heartbeat": 0x700,
}
#: Function codes a node receives, by name: base + node_id.
RECEIVE = {
    "rpdo1": 0x200,
    "rpdo2": 0x300,
    "rpdo3": 0x400,
    "rpdo4": 0x500,
    "sdo_rx": 0x600,
}
ALL = {**TRANSMIT, **RECEIVE}


def cob_id(name: str, node_id: int) -> int:
    return ALL[name] + node_id


def split(cob: int) -> tuple[str, int] | None:
    """The object name and node id of a standard COB-ID of the predefined
    connection set (``0x182`` -> ``("tpdo1", 2)``), or None (NMT, SYNC and
    the ids outside the set)."""
    for name, base in ALL.items():
        if 1 <= cob - base <= 127:
            return name, cob - base
    return None


def hb_cob_id(node_id: int) -> int:
    return TRANSMIT["heartbeat"] + node_id
