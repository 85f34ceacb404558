"""NMT slave logic of an emulated node (CiA 301, pure: no bus, no time).

The states are :class:`candiag.model.types.NMTState` (with their heartbeat
codes); ``BOOTUP`` stands for *initialising*, which a node only passes
through on power-on and on a reset.
"""

from __future__ import annotations

import enum

from candiag.model.types import NMTState


class NMTCommand(enum.IntEnum):
    """Command specifiers of the NMT frame (COB-ID 0x000, data [cs, node])."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82

    @property
    def is_reset(self) -> bool:
        return self in (NMTCommand.RESET_NODE, NMTCommand.RESET_COMMUNICATION)


class Service(enum.Enum):
    """Communication services whose availability depends on the NMT state."""

    NMT = "nmt"
    HEARTBEAT = "heartbeat"
    SDO = "sdo"
    SYNC = "sync"
    EMCY = "emcy"
    PDO = "pdo"


#: CiA 301, services per NMT state: in stopped only NMT and heartbeat.
SERVICES: dict[NMTState, frozenset[Service]] = {
    NMTState.BOOTUP: frozenset(),
    NMTState.PRE_OPERATIONAL: frozenset(
        {Service.NMT, Service.HEARTBEAT, Service.SDO, Service.SYNC, Service.EMCY}
    ),
    NMTState.OPERATIONAL: frozenset(Service),
    NMTState.STOPPED: frozenset({Service.NMT, Service.HEARTBEAT}),
}

#: The state a non-reset command leads to (from any state).
TARGET_STATE: dict[NMTCommand, NMTState] = {
    NMTCommand.START: NMTState.OPERATIONAL,
    NMTCommand.STOP: NMTState.STOPPED,
    NMTCommand.ENTER_PRE_OPERATIONAL: NMTState.PRE_OPERATIONAL,
}


def allowed(state: NMTState, service: Service) -> bool:
    return service in SERVICES[state]


def parse_command(data: bytes, node_id: int) -> NMTCommand | None:
    """The command in an NMT frame if it addresses ``node_id`` (its own id
    or 0, broadcast); None for other nodes, unknown specifiers and frames
    that are not two bytes long."""
    if len(data) != 2:
        return None
    specifier, target = data[0], data[1]
    if target not in (0, node_id):
        return None
    try:
        return NMTCommand(specifier)
    except ValueError:
        return None


def command_frame(command: NMTCommand, node_id: int = 0) -> bytes:
    """The data of an NMT frame (for tests and masters)."""
    return bytes((int(command), node_id))
