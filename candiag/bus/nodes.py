"""Reinitialising a CANopen node: the repair of a ``canopen_node`` (DESIGN.md,
"Repair").

The sequence, each step bounded in time and recorded with its duration::

    reset        NMT reset node (0x81) or reset communication (0x82), per the
                 model's ``reset``
    boot_up      the node's boot-up (0x700+id, data 0x00) within
                 ``boot_timeout_ms``
    sdo          each of the model's SDO writes: download, upload, compare
    start        NMT start (0x01)
    operational  a heartbeat in the operational state (0x05) within
                 3 x the heartbeat period + a margin

The sequence stops at the first failed step; a node that does not come back
is a failed repair that names that step. The boot-up and heartbeats are
watched on raw frames by a listener of our own (canopen's
``nmt.wait_for_bootup`` misses a boot-up followed at once by a heartbeat).
SDO abort codes are decoded (:data:`SDO_ABORT_CODES`, CiA 301).

Two ways in: :func:`reinitialise` for one node on a canopen Network or a
python-can Bus, and :class:`NodeRepairer`, which keeps one Network for a
model bus and serves the agent (``reinit``, and ``execute`` as the
Supervisor's ``"reinit"`` executor). The Bus given is not closed here. It
must not be the one a :class:`~candiag.bus.source.FrameSource` reads: two
readers of one Bus split its frames between them. Open a second Bus on the
same channel.
"""

from __future__ import annotations

import enum
import logging
import struct
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Callable

import can
import canopen
from canopen import objectdictionary as od
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from ..errors import AdapterError
from ..model.types import Component, Kind, Model, NMTState, SdoWrite

logger = logging.getLogger(__name__)

Clock = Callable[[], float]
#: ``expect_bootup(node, until)``: told before a reset that the boot-up of
#: the node named ``node`` is expected until ``until`` (the repairer's clock).
ExpectBootup = Callable[[str, float], None]

HEARTBEAT_BASE = 0x700
HEARTBEAT_TIME = 0x1017
NMT_START, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x81, 0x82
RESET_COMMANDS = {"node": NMT_RESET_NODE, "communication": NMT_RESET_COMMUNICATION}

#: SDO abort codes, CiA 301 table 22.
SDO_ABORT_CODES: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "client/server command specifier not valid or unknown",
    0x05040002: "invalid block size",
    0x05040003: "invalid sequence number",
    0x05040004: "CRC error",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed the PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility in the device",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06070012: "data type does not match, length of service parameter too high",
    0x06070013: "data type does not match, length of service parameter too low",
    0x06090011: "subindex does not exist",
    0x06090030: "value range of parameter exceeded",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x06090036: "maximum value is less than minimum value",
    0x060A0023: "resource not available: SDO connection",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored to the application because of local control",
    0x08000022: "data cannot be transferred or stored to the application because of the "
                "present device state",
    0x08000023: "object dictionary dynamic generation failed or no object dictionary is present",
    0x08000024: "no data available",
}


def describe_abort(code: int) -> str:
    """``0x06020000 object does not exist in the object dictionary``."""
    return f"0x{code:08X} {SDO_ABORT_CODES.get(code, 'unknown abort code')}"


# -- the report ------------------------------------------------------------------


class NodeStep(str, enum.Enum):
    RESET = "reset"
    BOOT_UP = "boot_up"
    SDO = "sdo"
    START = "start"
    OPERATIONAL = "operational"


@dataclass(frozen=True)
class StepReport:
    """One step. An SDO step names its object (``index``, ``subindex``);
    ``abort_code`` is the SDO abort (the server's, or the client's
    0x05040000 on a timeout)."""

    step: NodeStep
    ok: bool
    duration_s: float
    detail: str = ""
    index: int | None = None
    subindex: int | None = None
    abort_code: int | None = None

    @property
    def name(self) -> str:
        if self.index is None:
            return self.step.value
        return f"{self.step.value} 0x{self.index:04X}:{self.subindex or 0:02X}"

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"step": self.name, "ok": self.ok,
                               "ms": round(self.duration_s * 1e3, 3)}
        if self.detail:
            out["detail"] = self.detail
        if self.abort_code is not None:
            out["abort_code"] = f"0x{self.abort_code:08X}"
            out["abort"] = SDO_ABORT_CODES.get(self.abort_code, "unknown abort code")
        return out


@dataclass(frozen=True)
class NodeRepairReport:
    """What a reinitialisation did, step by step (it stops at the first
    failed step)."""

    node: str
    node_id: int
    reset: str
    steps: tuple[StepReport, ...]
    duration_s: float

    @property
    def ok(self) -> bool:
        return bool(self.steps) and all(s.ok for s in self.steps)

    @property
    def failed_step(self) -> StepReport | None:
        return next((s for s in self.steps if not s.ok), None)

    def describe(self) -> str:
        failed = self.failed_step
        head = f"reinit of {self.node} (node {self.node_id}, reset {self.reset})"
        if failed is None:
            return f"{head}: done in {self.duration_s * 1e3:.0f} ms"
        return f"{head}: failed at {failed.name}: {failed.detail}"

    def to_json(self) -> dict[str, Any]:
        failed = self.failed_step
        return {"node": self.node, "node_id": self.node_id, "reset": self.reset, "ok": self.ok,
                "failed_step": failed.name if failed else None,
                "ms": round(self.duration_s * 1e3, 3),
                "steps": [s.to_json() for s in self.steps]}


class NodeRepairError(AdapterError):
    """A reinitialisation failed (raised by :meth:`NodeRepairer.execute`
    only, so that the Supervisor records the step as failed); ``report``
    says where."""

    def __init__(self, report: NodeRepairReport) -> None:
        self.report = report
        super().__init__(report.describe())


@dataclass(frozen=True)
class Timeouts:
    """Bounds of the steps. ``boot_s`` None: the node's ``boot_timeout_ms``.
    ``sdo_s`` is the wait for each SDO response, tried ``1 + sdo_retries``
    times. The operational heartbeat is awaited ``heartbeat_factor`` times
    the heartbeat period plus ``margin_s``."""

    boot_s: float | None = None
    sdo_s: float = 0.5
    sdo_retries: int = 1
    heartbeat_factor: float = 3.0
    margin_s: float = 0.2


# -- raw frames -------------------------------------------------------------------


class FrameWatch(can.Listener):
    """Collects the data of the frames of armed COB-IDs (a listener on the
    Network's Notifier; it never raises, so the reader never dies of it)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frames: dict[int, list[bytes]] = {}

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        if msg.arbitration_id not in self._frames:
            return
        with self._cond:
            frames = self._frames.get(msg.arbitration_id)
            if frames is not None:
                frames.append(bytes(msg.data))
                self._cond.notify_all()

    def arm(self, cob_id: int) -> None:
        """Collect ``cob_id`` from now on (anything collected before is
        dropped)."""
        with self._cond:
            self._frames[cob_id] = []

    def disarm(self, cob_id: int) -> None:
        with self._cond:
            self._frames.pop(cob_id, None)

    def wait_for(self, cob_id: int, wanted: Callable[[bytes], bool],
                 timeout_s: float) -> tuple[bool, list[bytes]]:
        """Wait until a frame of ``cob_id`` since :meth:`arm` satisfies
        ``wanted``; returns (found, every frame seen since arm)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                seen = list(self._frames.get(cob_id, ()))
                if any(wanted(d) for d in seen):
                    return True, seen
                left = deadline - time.monotonic()
                if left <= 0:
                    return False, seen
                self._cond.wait(left)

    def stop(self) -> None:  # called by Notifier.stop
        pass


# -- SDO values -----------------------------------------------------------------


def encode_sdo(write: SdoWrite, dictionary: od.ObjectDictionary) -> bytes:
    """The bytes of an SDO write: an integer in its ``size`` bytes (signed
    if negative), else by the EDS entry's type; a float by its size (4 or
    8, else the EDS); a string as UTF-8; bytes as given. ValueError says
    why a value cannot be encoded."""
    value = write.value
    where = f"0x{write.index:04X}:{write.subindex:02X}"
    if isinstance(value, bytes):
        return value
    if isinstance(value, str):
        return value.encode("utf-8")
    if write.size is not None:
        if isinstance(value, float):
            if write.size not in (4, 8):
                raise ValueError(f"a float takes 4 or 8 bytes, not {write.size} ({where})")
            return struct.pack("<f" if write.size == 4 else "<d", value)
        try:
            return int(value).to_bytes(write.size, "little", signed=value < 0)
        except OverflowError:
            raise ValueError(f"value {value} does not fit in {write.size} bytes ({where})") from None
    var = dictionary.get_variable(write.index, write.subindex)
    if var is None:
        raise ValueError(f"no size given and {where} is not in the node's EDS")
    try:
        return var.encode_raw(value)
    except (struct.error, ValueError, TypeError, OverflowError) as exc:
        raise ValueError(f"value {value!r} does not fit {where} ({var.name}): {exc}") from None


def same_value(written: bytes, read: bytes) -> bool:
    """Read back equal to written; a device may answer an integer in more
    bytes than written (zero padding)."""
    if read == written:
        return True
    return len(read) > len(written) and read.startswith(written) and not any(read[len(written):])


def heartbeat_period_ms(node: Component) -> int:
    """The period the node has after its configuration: the last SDO write
    to 0x1017:00, else the model's ``heartbeat_ms``."""
    period = int(node.params.get("heartbeat_ms") or 0)
    for write in node.params.get("sdo") or ():
        if write.index == HEARTBEAT_TIME and write.subindex == 0 and isinstance(write.value, int):
            period = write.value
    return period


# -- the sequence ---------------------------------------------------------------------


def remote_node(node: Component) -> canopen.RemoteNode:
    """A RemoteNode with the node's EDS, or an empty object dictionary."""
    eds = node.params.get("eds")
    dictionary: od.ObjectDictionary | str = str(eds) if eds else od.ObjectDictionary()
    try:
        return canopen.RemoteNode(int(node.params["node_id"]), dictionary)  # type: ignore[arg-type]
    except (OSError, ValueError, KeyError) as exc:
        raise AdapterError(f"cannot load EDS {eds} of {node.id}: {exc}") from exc


class _Reinit:
    """One run of the sequence for ``node`` through ``remote`` (associated
    with a connected Network) and ``watch`` (on that Network's Notifier)."""

    def __init__(self, node: Component, remote: canopen.RemoteNode, watch: FrameWatch,
                 clock: Clock, timeouts: Timeouts, expect_bootup: ExpectBootup | None) -> None:
        self.node = node
        self.node_id = int(node.params["node_id"])
        self.reset = str(node.params.get("reset") or "node")
        self.remote = remote
        self.watch = watch
        self.clock = clock
        self.timeouts = timeouts
        self.expect_bootup = expect_bootup
        self.hb_cob = HEARTBEAT_BASE + self.node_id
        self.steps: list[StepReport] = []
        boot = timeouts.boot_s
        self.boot_s = boot if boot is not None else float(node.params.get("boot_timeout_ms") or 2000) / 1e3
        self.hb_ms = heartbeat_period_ms(node)
        self.operational_s = timeouts.heartbeat_factor * self.hb_ms / 1e3 + timeouts.margin_s

    def run(self) -> NodeRepairReport:
        t0 = self.clock()
        logger.info("reinit started: node=%s node_id=%d reset=%s", self.node.id, self.node_id, self.reset)
        sdo = self.remote.sdo
        saved = sdo.RESPONSE_TIMEOUT, sdo.MAX_RETRIES
        sdo.RESPONSE_TIMEOUT = self.timeouts.sdo_s
        sdo.MAX_RETRIES = self.timeouts.sdo_retries + 1  # canopen counts attempts; 0 is for ever
        self.watch.arm(self.hb_cob)
        try:
            self._sequence()
        finally:
            self.watch.disarm(self.hb_cob)
            sdo.RESPONSE_TIMEOUT, sdo.MAX_RETRIES = saved
        report = NodeRepairReport(self.node.id, self.node_id, self.reset, tuple(self.steps),
                                  self.clock() - t0)
        failed = report.failed_step
        if failed is None:
            logger.info("reinit done: node=%s node_id=%d ms=%.0f", self.node.id, self.node_id,
                        report.duration_s * 1e3)
        else:
            logger.error("reinit failed: node=%s node_id=%d step=%s ms=%.0f reason=%s", self.node.id,
                         self.node_id, failed.name.replace(" ", "_"), report.duration_s * 1e3,
                         failed.detail)
        return report

    def _record(self, step: NodeStep, began: float, ok: bool, detail: str = "", **extra: Any) -> bool:
        self.steps.append(StepReport(step, ok, self.clock() - began, detail, **extra))
        return ok

    def _sequence(self) -> None:
        if not self._reset() or not self._boot_up():
            return
        for write in self.node.params.get("sdo") or ():
            if not self._sdo(write):
                return
        if self._start():
            self._operational()

    def _nmt(self, code: int) -> str | None:
        try:
            self.remote.nmt.send_command(code)
        except (can.CanError, OSError, RuntimeError) as exc:
            return f"cannot send NMT 0x{code:02X}: {exc}"
        return None

    def _reset(self) -> bool:
        began = self.clock()
        if self.expect_bootup is not None:
            try:
                self.expect_bootup(self.node.id, began + self.boot_s + self.operational_s)
            except Exception:  # noqa: BLE001 - the agent's hook must not stop a repair
                logger.exception("expect_bootup hook failed: node=%s", self.node.id)
        code = RESET_COMMANDS.get(self.reset)
        if code is None:
            return self._record(NodeStep.RESET, began, False, f"unknown reset {self.reset!r}")
        self.watch.arm(self.hb_cob)  # only what follows the command counts
        error = self._nmt(code)
        return self._record(NodeStep.RESET, began, error is None,
                            error or f"NMT reset {self.reset} (0x{code:02X}) sent")

    def _boot_up(self) -> bool:
        began = self.clock()
        found, seen = self.watch.wait_for(self.hb_cob, lambda d: len(d) >= 1 and d[0] == 0x00,
                                          self.boot_s)
        if found:
            return self._record(NodeStep.BOOT_UP, began, True, "boot-up received")
        return self._record(NodeStep.BOOT_UP, began, False,
                            f"no boot-up within {self.boot_s * 1e3:.0f} ms; {_heard(seen)}")

    def _sdo(self, write: SdoWrite) -> bool:
        began = self.clock()
        where = {"index": write.index, "subindex": write.subindex}
        try:
            data = encode_sdo(write, self.remote.object_dictionary)
        except ValueError as exc:
            return self._record(NodeStep.SDO, began, False, str(exc), **where)
        attempts = self.timeouts.sdo_retries + 1
        for phase in ("download", "upload"):
            try:
                if phase == "download":
                    self.remote.sdo.download(write.index, write.subindex, data)
                else:
                    read = self.remote.sdo.upload(write.index, write.subindex)
            except SdoAbortedError as exc:
                return self._record(NodeStep.SDO, began, False,
                                    f"{phase} aborted by the node: {describe_abort(exc.code)}",
                                    abort_code=exc.code, **where)
            except SdoCommunicationError as exc:
                return self._record(
                    NodeStep.SDO, began, False,
                    f"{phase}: no SDO response within {self.timeouts.sdo_s * 1e3:.0f} ms "
                    f"({attempts} attempt{'s' if attempts != 1 else ''}): {exc}",
                    abort_code=0x05040000, **where)
            except (can.CanError, OSError, RuntimeError) as exc:
                return self._record(NodeStep.SDO, began, False, f"{phase} failed: {exc}", **where)
        if not same_value(data, read):
            return self._record(NodeStep.SDO, began, False,
                                f"read back 0x{read.hex()}, wrote 0x{data.hex()}", **where)
        return self._record(NodeStep.SDO, began, True, f"wrote and read back 0x{data.hex()}", **where)

    def _start(self) -> bool:
        began = self.clock()
        self.watch.arm(self.hb_cob)
        error = self._nmt(NMT_START)
        return self._record(NodeStep.START, began, error is None, error or "NMT start (0x01) sent")

    def _operational(self) -> bool:
        began = self.clock()
        if self.hb_ms <= 0:
            return self._record(NodeStep.OPERATIONAL, began, True,
                                "not checked: the node has no heartbeat (heartbeat_ms 0)")
        code = NMTState.OPERATIONAL.code
        found, seen = self.watch.wait_for(self.hb_cob, lambda d: len(d) >= 1 and d[0] & 0x7F == code,
                                          self.operational_s)
        if found:
            return self._record(NodeStep.OPERATIONAL, began, True, "operational heartbeat received")
        return self._record(NodeStep.OPERATIONAL, began, False,
                            f"no operational heartbeat within {self.operational_s * 1e3:.0f} ms; "
                            f"{_heard(seen)}")


def _heard(seen: list[bytes]) -> str:
    """What the node's heartbeats said, for a failed step's detail."""
    if not seen:
        return "nothing heard from the node"
    states = []
    for data in seen:
        try:
            name = NMTState.from_code(data[0] & 0x7F).value if data else "empty frame"
        except ValueError:
            name = f"0x{data[0]:02X}"
        if name not in states:
            states.append(name)
    return f"heartbeats kept coming in state {', '.join(states)} ({len(seen)} seen)"


# -- entry points ------------------------------------------------------------------


def reinitialise(node: Component, network_or_bus: canopen.Network | can.BusABC, *,
                 clock: Clock = time.monotonic, timeouts: Timeouts = Timeouts(),
                 expect_bootup: ExpectBootup | None = None) -> NodeRepairReport:
    """Reinitialise ``node`` on a connected canopen Network, or on a
    python-can Bus (a Network is made for the call and its reader stopped
    after; the Bus stays open)."""
    if node.kind is not Kind.CANOPEN_NODE:
        raise AdapterError(f"{node.id} is a {node.kind.value}, not a canopen_node")
    if isinstance(network_or_bus, canopen.Network):
        with _Attached(network_or_bus, node) as (remote, watch):
            return _Reinit(node, remote, watch, clock, timeouts, expect_bootup).run()
    with _OwnNetwork(network_or_bus) as network, _Attached(network, node) as (remote, watch):
        return _Reinit(node, remote, watch, clock, timeouts, expect_bootup).run()


class _OwnNetwork:
    """A Network with its own Notifier on a Bus it does not own."""

    def __init__(self, bus: can.BusABC, cycle_s: float = 0.1) -> None:
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = cycle_s
        try:
            self.network.connect()
        except ValueError as exc:  # the Bus has a Notifier already
            raise AdapterError(f"cannot listen on {bus.channel_info}: {exc}") from exc

    def __enter__(self) -> canopen.Network:
        return self.network

    def __exit__(self, *exc: object) -> None:
        _stop_network(self.network)


def _stop_network(network: canopen.Network) -> None:
    """Stop the Network's reader, leave the Bus open (Network.disconnect
    would shut it down)."""
    for node_id in list(network):
        del network[node_id]
    notifier = network.notifier
    if notifier is not None:
        notifier.stop(network.NOTIFIER_CYCLE * 5 + 1.0)
        network.notifier = None
    network.bus = None


class _Attached:
    """The node's RemoteNode on ``network`` (the one already there, or a
    new one removed afterwards) and a FrameWatch on its Notifier."""

    def __init__(self, network: canopen.Network, node: Component) -> None:
        if network.notifier is None:
            raise AdapterError("the canopen Network is not connected")
        if network.notifier.exception is not None:
            raise AdapterError(f"the canopen Network's reader stopped: {network.notifier.exception}")
        self.network = network
        node_id = int(node.params["node_id"])
        existing = network.nodes.get(node_id)
        self.added = not isinstance(existing, canopen.RemoteNode)
        self.remote = network.add_node(remote_node(node)) if self.added else existing
        self.watch = FrameWatch()
        network.notifier.add_listener(self.watch)

    def __enter__(self) -> tuple[canopen.RemoteNode, FrameWatch]:
        return self.remote, self.watch

    def __exit__(self, *exc: object) -> None:
        notifier = self.network.notifier
        if notifier is not None:
            notifier.remove_listener(self.watch)
        if self.added and self.network.nodes.get(self.remote.id) is self.remote:
            del self.network[self.remote.id]


class NodeRepairer:
    """Reinitialises the CANopen nodes of one model bus through one
    canopen Network on ``bus`` (a Bus of its own, see the module doc; it
    stays open after :meth:`close`). ``expect_bootup`` (kept as the
    attribute ``heartbeat_hook``, which may be set later) is called as
    ``expect_bootup(node_name, until)`` before each reset, so that the
    agent's heartbeat observer takes the boot-up for the expected one
    (``until`` on ``clock``, the agent's monotonic clock). One
    reinitialisation at a time."""

    def __init__(self, model: Model, bus_id: str, bus: can.BusABC, *,
                 expect_bootup: ExpectBootup | None = None, clock: Clock = time.monotonic,
                 timeouts: Timeouts = Timeouts()) -> None:
        if model.components.get(bus_id) is None or model.components[bus_id].kind is not Kind.BUS:
            raise AdapterError(f"no bus {bus_id} in model {model.name}")
        self.model = model
        self.bus_id = bus_id
        self.heartbeat_hook = expect_bootup
        self.clock = clock
        self.timeouts = timeouts
        self.nodes: dict[str, Component] = {
            c.id: c for c in model.components.values()
            if c.kind is Kind.CANOPEN_NODE and c.params.get("bus") == bus_id}
        self._by_id = {int(c.params["node_id"]): c for c in self.nodes.values()}
        self._remotes: dict[str, canopen.RemoteNode] = {}
        self._lock = threading.Lock()
        self._owner = _OwnNetwork(bus)
        self.network = self._owner.network
        self.watch = FrameWatch()
        assert self.network.notifier is not None
        self.network.notifier.add_listener(self.watch)

    def _component(self, node: str | int | Component) -> Component:
        if isinstance(node, Component):
            found = self.nodes.get(node.id)
        elif isinstance(node, int):
            found = self._by_id.get(node)
        else:
            found = self.nodes.get(node)
        if found is None:
            known = ", ".join(f"{c.id} ({c.params['node_id']})" for c in self.nodes.values()) or "none"
            raise AdapterError(f"no CANopen node {node} on bus {self.bus_id} (known: {known})")
        return found

    def _remote(self, node: Component) -> canopen.RemoteNode:
        remote = self._remotes.get(node.id)
        if remote is None:
            remote = self._remotes[node.id] = self.network.add_node(remote_node(node))
        return remote

    def reinit(self, node: str | int | Component) -> NodeRepairReport:
        """Reinitialise a node of this bus, by name, node id or component."""
        comp = self._component(node)
        with self._lock:
            if self.network.notifier is None:
                raise AdapterError(f"node repairer of {self.bus_id} is closed")
            self._check_reader()
            return _Reinit(comp, self._remote(comp), self.watch, self.clock, self.timeouts,
                           self.heartbeat_hook).run()

    def _check_reader(self) -> None:
        """A Notifier's reader dies at a bus error (an interface taken down,
        say) and only records it: start a new one on the same Bus."""
        notifier = self.network.notifier
        if notifier is None or notifier.exception is None:
            return
        logger.warning("reader restarted: bus=%s error=%s", self.bus_id, notifier.exception)
        notifier.stop(self.network.NOTIFIER_CYCLE * 5 + 1.0)
        bus = self.network.bus
        assert bus is not None
        self.network.notifier = can.Notifier(bus, [*self.network.listeners, self.watch],
                                             self.network.NOTIFIER_CYCLE)

    def execute(self, step: Any) -> NodeRepairReport:
        """The Supervisor's executor for ``reinit`` steps: the report, or
        :class:`NodeRepairError` (carrying it) when the node did not come
        back."""
        report = self.reinit(step.component)
        if not report.ok:
            raise NodeRepairError(report)
        return report

    def close(self) -> None:
        """Stop the reader thread (the Bus stays open)."""
        self._remotes.clear()
        _stop_network(self.network)

    def __enter__(self) -> "NodeRepairer":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


__all__ = [
    "ExpectBootup", "FrameWatch", "NodeRepairError", "NodeRepairReport", "NodeRepairer", "NodeStep",
    "SDO_ABORT_CODES", "StepReport", "Timeouts", "describe_abort", "encode_sdo", "reinitialise",
]
