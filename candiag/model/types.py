"""The system model: components, connections and observers (DESIGN.md).

Every record is a frozen dataclass; a :class:`Model` is built once by the
loader (or by code, e.g. the benchmark's generator) and never changed.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping


class Kind(str, enum.Enum):
    """What a component is: the things that can be abnormal, AB(c)."""

    SERVICE = "service"
    CANOPEN_NODE = "canopen_node"
    CAN_NODE = "can_node"
    BUS = "bus"
    BROKER = "broker"


class ConnectionType(str, enum.Enum):
    """How a connection is carried. Calls and shared resources are strong
    (restarts propagate over them); events and frames are weak."""

    CALL = "call"
    RESOURCE = "resource"
    EVENT = "event"
    FRAME = "frame"

    @property
    def strong_by_default(self) -> bool:
        return self in (ConnectionType.CALL, ConnectionType.RESOURCE)


class FaultMode(str, enum.Enum):
    """``weak``: an abnormal component may do anything (the paper's model).
    ``all_outputs_fail``: AB(c) -> not ok(y) for each direct output y, so
    one healthy output exonerates c."""

    WEAK = "weak"
    ALL_OUTPUTS_FAIL = "all_outputs_fail"


class Backend(str, enum.Enum):
    """How a service is stopped and started by the repair executor."""

    PROCESS = "process"
    SYSTEMD = "systemd"
    OBSERVE = "observe"


class ObserverType(str, enum.Enum):
    PERIODIC_EVENT = "periodic_event"
    CONDITIONAL_EVENT = "conditional_event"
    PERIODIC_CALL = "periodic_call"
    THREADS = "threads"
    PERIODIC_FRAME = "periodic_frame"
    CONDITIONAL_FRAME = "conditional_frame"
    HEARTBEAT = "heartbeat"
    EMCY = "emcy"
    BUS_STATE = "bus_state"
    ALIVE = "alive"
    PROGRESS = "progress"
    MEMORY = "memory"
    SIGNAL_RANGE = "signal_range"
    SIGNAL_CHANGE = "signal_change"
    MESSAGE_COUNTER = "message_counter"
    NODE_GUARD = "node_guard"
    #: implicit (the loader's): frames beside a periodic frame's cadence, on
    #: the bus's foreign transmitter (observers/cadence.py)
    FOREIGN_FRAMES = "foreign_frames"


#: Observers that watch a connection (their violation is not ok(y)).
CONNECTION_OBSERVERS = frozenset(
    {
        ObserverType.PERIODIC_EVENT,
        ObserverType.CONDITIONAL_EVENT,
        ObserverType.PERIODIC_CALL,
        ObserverType.PERIODIC_FRAME,
        ObserverType.CONDITIONAL_FRAME,
        ObserverType.HEARTBEAT,
        ObserverType.SIGNAL_RANGE,
        ObserverType.SIGNAL_CHANGE,
        ObserverType.MESSAGE_COUNTER,
        ObserverType.NODE_GUARD,
    }
)

#: Observers of a DBC message's decoded signal (observers/signals.py).
SIGNAL_OBSERVERS = frozenset(
    {ObserverType.SIGNAL_RANGE, ObserverType.SIGNAL_CHANGE, ObserverType.MESSAGE_COUNTER})


class ObserverState(str, enum.Enum):
    """What an observer reports (DESIGN.md): ``unknown`` until it has
    watched long enough to tell."""

    OK = "ok"
    VIOLATED = "violated"
    UNKNOWN = "unknown"


class NMTState(str, enum.Enum):
    """CANopen NMT states with their heartbeat codes (CiA 301)."""

    BOOTUP = "bootup"
    STOPPED = "stopped"
    OPERATIONAL = "operational"
    PRE_OPERATIONAL = "pre_operational"

    @property
    def code(self) -> int:
        return _NMT_CODES[self]

    @classmethod
    def from_code(cls, code: int) -> "NMTState":
        state = _NMT_BY_CODE.get(code)
        if state is None:
            raise ValueError(f"unknown NMT state code 0x{code:02X}")
        return state


_NMT_CODES = {
    NMTState.BOOTUP: 0x00,
    NMTState.STOPPED: 0x04,
    NMTState.OPERATIONAL: 0x05,
    NMTState.PRE_OPERATIONAL: 0x7F,
}
#: from_code's table (every heartbeat: a lookup, not a walk of _NMT_CODES)
_NMT_BY_CODE = {code: state for state, code in _NMT_CODES.items()}

#: Prior fault probability by kind, where a component gives none.
DEFAULT_PRIORS: Mapping[Kind, float] = MappingProxyType(
    {
        Kind.SERVICE: 0.05,
        Kind.CANOPEN_NODE: 0.02,
        Kind.CAN_NODE: 0.02,
        Kind.BUS: 0.01,
        Kind.BROKER: 0.01,
    }
)

#: Each bus's implicit component for a transmitter the model does not name
#: (a foreign node, a tool left on the bus): a CAN node of this prior that
#: is never restarted. Frames on a model id faster than its producer sends
#: them, or with a DLC it never sends, may be its (DESIGN.md).
FOREIGN_PRIOR = 0.001
FOREIGN_DESCRIPTION = "a transmitter the model does not name"


def foreign_id(bus: str) -> str:
    """The id of bus ``bus``'s implicit foreign transmitter."""
    return f"{bus}.foreign"


@dataclass(frozen=True)
class Mode:
    """One way a component fails (GDE+): AB_name(c) with its own prior.
    ``outputs_fail``: every direct output fails, so one observed ok output
    refutes the mode (FaultMode.ALL_OUTPUTS_FAIL). ``seen_by``: the mode
    shows on the component's own observers of these types (a degraded bus
    on its bus-state observer): it is a candidate only while one of them is
    violated. ``restart``: a restart repairs it; else the mode is reported,
    not restarted."""

    name: str
    prior: float
    outputs_fail: bool = False
    seen_by: frozenset[ObserverType] = frozenset()
    restart: bool = True

    @property
    def free(self) -> bool:
        """The paper's weak model: nothing observed can refute it."""
        return not self.outputs_fail and not self.seen_by


#: The name of the paper's weak mode: abnormal, in no particular way.
PLAIN_MODE = "abnormal"

#: The single mode of the old syntax (``fault_mode`` and ``prior``).
SINGLE_MODE_NAMES: Mapping[FaultMode, str] = MappingProxyType(
    {FaultMode.WEAK: PLAIN_MODE, FaultMode.ALL_OUTPUTS_FAIL: "dead"})

#: A bus's modes where its model names none: ``dead`` (every frame on it
#: stops; restarted) at the bus's prior, and ``degraded`` (error frames,
#: error-passive, bus-off: frames may still pass; seen by the bus-state
#: observer; reported, not restarted) at this fraction of it, so that a bus
#: whose frames all stopped is taken for dead.
DEGRADED_PRIOR_FACTOR = 0.5


def default_modes(kind: Kind, prior: float) -> tuple[Mode, ...]:
    """The modes of a component of ``kind`` whose model gives neither
    ``fault_mode`` nor ``modes``."""
    mode = DEFAULT_FAULT_MODES[kind]
    single = Mode(SINGLE_MODE_NAMES[mode], prior, mode is FaultMode.ALL_OUTPUTS_FAIL)
    if kind is not Kind.BUS:
        return (single,)
    return (single, Mode("degraded", prior * DEGRADED_PRIOR_FACTOR,
                         seen_by=frozenset({ObserverType.BUS_STATE}), restart=False))


DEFAULT_FAULT_MODES: Mapping[Kind, FaultMode] = MappingProxyType(
    {
        Kind.SERVICE: FaultMode.WEAK,
        Kind.CANOPEN_NODE: FaultMode.WEAK,
        Kind.CAN_NODE: FaultMode.WEAK,
        Kind.BUS: FaultMode.ALL_OUTPUTS_FAIL,
        Kind.BROKER: FaultMode.ALL_OUTPUTS_FAIL,
    }
)


@dataclass(frozen=True)
class RateLimit:
    """At most ``burst`` repairs of a component within ``interval_s``
    (systemd's StartLimitBurst / StartLimitIntervalSec)."""

    burst: int = 3
    interval_s: float = 300.0


@dataclass(frozen=True)
class RepairSettings:
    """How a component is repaired. ``stop_delays_s`` are the waits after
    SIGINT and after SIGTERM (the paper: 5 s and 5 s)."""

    stop_delays_s: tuple[float, float] = (5.0, 5.0)
    start_timeout_s: float = 10.0
    rate_limit: RateLimit = RateLimit()
    safe_state: tuple[str, ...] = ()


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download of a node's configuration."""

    index: int
    subindex: int
    value: int | float | str | bytes
    size: int | None = None  # bytes, for integers; None: from the EDS


@dataclass(frozen=True)
class PdoParameters:
    """A PDO's communication parameters (CiA 301: 0x1400+n-1 for an RPDO,
    0x1800+n-1 for a TPDO), as the node's EDS or DCF gives them, with the
    model's own SDO writes to them on top. ``valid`` is bit 31 of the COB-ID
    entry clear; ``inhibit_ms`` (sub 3, 100 us units) and ``event_ms``
    (sub 5) are a TPDO's, None where the file has no such entry."""

    cob_id: int
    extended: bool
    valid: bool
    transmission_type: int | None = None
    inhibit_ms: float | None = None
    event_ms: int | None = None

    @property
    def event_driven(self) -> bool:
        """Sent on an event or its timer (types 254, 255), not on SYNC."""
        return self.transmission_type in (254, 255)


@dataclass(frozen=True)
class Component:
    """A thing that can be abnormal. Kind-specific settings live in
    ``params`` (read-only), e.g. ``run``/``backend`` for a service,
    ``node_id``/``bus``/``heartbeat_ms`` for a CANopen node, ``interface``/
    ``channel``/``bitrate`` for a bus, ``host``/``port`` for a broker."""

    id: str
    kind: Kind
    prior: float
    fault_mode: FaultMode
    repair: RepairSettings = RepairSettings()
    params: Mapping[str, object] = field(default_factory=lambda: MappingProxyType({}))
    #: the ways it fails; empty: the one mode ``fault_mode`` at ``prior``
    modes: tuple[Mode, ...] = ()

    @property
    def fault_modes(self) -> tuple[Mode, ...]:
        """Its modes, at least one (the old syntax gives exactly one)."""
        if self.modes:
            return self.modes
        return (Mode(SINGLE_MODE_NAMES[self.fault_mode], self.prior,
                     self.fault_mode is FaultMode.ALL_OUTPUTS_FAIL),)

    @property
    def best_mode(self) -> Mode:
        """The most likely mode (the first of equals)."""
        return max(self.fault_modes, key=lambda m: m.prior)

    def mode(self, name: str) -> Mode:
        for mode in self.fault_modes:
            if mode.name == name:
                return mode
        raise KeyError(f"{self.id} has no mode {name!r}; its modes: "
                       f"{', '.join(m.name for m in self.fault_modes)}")

    @property
    def backend(self) -> Backend | None:
        value = self.params.get("backend")
        return Backend(value) if value is not None else None

    @property
    def restartable(self) -> bool:
        return self.backend is not Backend.OBSERVE

    @property
    def implicit(self) -> bool:
        """Added by the loader, not named in the model file (a bus's
        foreign transmitter)."""
        return bool(self.params.get("implicit"))


@dataclass(frozen=True)
class Connection:
    """ok(y) of the paper: produced by ``producer``, consumed by
    ``consumers``, carried over ``via`` (a bus or a broker) if any.
    ``inputs`` is I(y): the connections the producer needs for this output
    (by default every connection it consumes)."""

    id: str
    type: ConnectionType
    producer: str
    consumers: tuple[str, ...]
    strong: bool
    inputs: tuple[str, ...]
    via: str | None = None
    topic: str | None = None
    cob_id: int | None = None
    mask: int | None = None
    extended: bool = False


@dataclass(frozen=True)
class Observer:
    """Watches a connection (``connection``) or a component itself
    (``component``). ``extra`` are components the observation also needs
    (a periodic call observer needs its client). ``suspects`` may break
    the connection too as far as this observer sees it (a bus's foreign
    transmitter, for a rate or DLC bound): its violation blames the
    connection's cone and them. Type-specific settings in ``params``."""

    id: str
    type: ObserverType
    connection: str | None = None
    component: str | None = None
    extra: tuple[str, ...] = ()
    params: Mapping[str, object] = field(default_factory=lambda: MappingProxyType({}))
    suspects: tuple[str, ...] = ()

    @property
    def window_ms(self) -> float:
        """The longest time this observer needs to notice a fault."""
        for key in ("max_gap_ms", "within_ms", "consumer_ms", "silent_ms", "life_ms"):
            value = self.params.get(key)
            if isinstance(value, (int, float)):
                return float(value)
        return 0.0


@dataclass(frozen=True)
class Model:
    """A whole system: components, connections and observers by id, in the
    order the file gave them."""

    name: str
    components: Mapping[str, Component]
    connections: Mapping[str, Connection]
    observers: Mapping[str, Observer]
    settle_ms: float | None = None
    source: str = "<model>"
    #: ``FILE:LINE:COL: warning: ...`` lines: not errors, but likely to fail
    #: when used (a program that is not found)
    warnings: tuple[str, ...] = ()

    # -- derived views (cheap; the kernel compiles its own index) --------
    def outputs(self, component: str) -> list[Connection]:
        """Direct outputs: connections produced by or carried over it."""
        return [
            c
            for c in self.connections.values()
            if c.producer == component or c.via == component
        ]

    def consumed(self, component: str) -> list[Connection]:
        return [c for c in self.connections.values() if component in c.consumers]

    def strong_dependencies(self, component: str) -> list[str]:
        """Components that ``component`` strongly depends on (servers of
        the strong connections it consumes)."""
        return sorted(
            {c.producer for c in self.consumed(component) if c.strong}
        )

    def weak_dependencies(self, component: str) -> list[str]:
        deps = {c.producer for c in self.consumed(component) if not c.strong}
        deps.update(
            c.via for c in self.connections.values()
            if c.via is not None and (c.producer == component or component in c.consumers)
        )
        deps.discard(component)
        return sorted(deps - set(self.strong_dependencies(component)))

    def strong_dependents(self, component: str) -> list[str]:
        """Components that strongly depend on ``component``."""
        found: set[str] = set()
        for conn in self.connections.values():
            if conn.strong and conn.producer == component:
                found.update(conn.consumers)
        return sorted(found)

    def observer_producer(self, observer: Observer) -> str:
        """The component that produces what the observer watches."""
        if observer.connection is not None:
            return self.connections[observer.connection].producer
        assert observer.component is not None
        return observer.component

    def derived_settle_ms(self) -> float:
        """Settle time: the model's, or the longest observer window plus a
        quarter of it (at least 100 ms)."""
        if self.settle_ms is not None:
            return self.settle_ms
        longest = max((o.window_ms for o in self.observers.values()), default=0.0)
        return max(100.0, longest * 1.25)
