"""Load a model from YAML (schema: docs/model.md), reporting every problem
at once with its position."""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from ..errors import ModelError
from . import canopen_ids, dbc, eds as device_files
from .fields import (
    ENV, FLAG, MATCH, MISSING, NAMES, TEXT, Check, Fields, Problems, as_map,
    choice, describe, integer, known, list_marks, number,
)
from .frames import check_cob_ids
from .located import MAX_BYTES, LMap, LoadProblem, Mark, decode, load as load_located
from .types import (
    CONNECTION_OBSERVERS, DEFAULT_FAULT_MODES, DEFAULT_PRIORS, FOREIGN_DESCRIPTION, FOREIGN_PRIOR,
    SIGNAL_OBSERVERS, Backend, Component, Connection, ConnectionType, FaultMode, Kind, Mode, Model,
    NMTState, Observer, ObserverType, PdoParameters, RateLimit, RepairSettings, SdoWrite,
    default_modes, foreign_id,
)

SECTIONS = ("name", "settle_ms", "defaults", "buses", "brokers", "services",
            "nodes", "can_nodes", "connections", "observers")
KIND_SECTION = {
    "buses": Kind.BUS, "brokers": Kind.BROKER, "services": Kind.SERVICE,
    "nodes": Kind.CANOPEN_NODE, "can_nodes": Kind.CAN_NODE,
}
COMMON_KEYS = ("prior", "fault_mode", "modes", "repair", "description")
MODE_KEYS = ("prior", "outputs", "seen_by", "restart")
KIND_KEYS = {
    Kind.SERVICE: ("run", "backend", "cwd", "env", "unit", "pid_file", "match", "ready_event",
                   "on_agent_exit", "user"),
    Kind.CANOPEN_NODE: ("node_id", "bus", "eds", "heartbeat_ms", "reset", "sdo", "emulate",
                        "boot_timeout_ms", "guarded_by", "guard_ms", "life_factor"),
    Kind.CAN_NODE: ("bus",),
    Kind.BUS: ("interface", "channel", "bitrate", "fd", "restart_ms", "options", "dbc"),
    Kind.BROKER: ("host", "port", "run", "backend", "unit", "cwd", "env"),
}
#: The upper bounds of numbers that have no natural one: a day in ms or s,
#: a million of a count.
DAY_MS, DAY_S, MANY = 86_400_000, 86_400, 1_000_000
#: A periodic frame's longest gap, in periods of its device's timer (an
#: EDS's event timer, a DBC's GenMsgCycleTime) where the model gives none:
#: as the heartbeat consumer time's default, three producer times.
CYCLE_TOLERANCE = 3.0
PROB = number(0.0, 1.0, open_lo=True, open_hi=True, what="a probability")
POS_MS = number(0.0, open_lo=True, what="a time in ms", cap=DAY_MS)
POS_S = number(0.0, open_lo=True, what="a time in s", cap=DAY_S)
BITRATE = integer(1, 8_000_000, "a bitrate in bit/s")
PORT = integer(1, 65535, "a port")

# Observer type -> (target key, target is a connection?, allowed target
# kinds or connection types, required params, optional params)
_POS_INT = integer(1, cap=MANY)
OBSERVER_SPECS: dict[ObserverType, tuple[str, bool, tuple, dict[str, Check], dict[str, Check]]] = {
    ObserverType.PERIODIC_EVENT: ("event", True, (ConnectionType.EVENT,), {"max_gap_ms": POS_MS},
                                  {"match": MATCH}),
    ObserverType.CONDITIONAL_EVENT: ("event", True, (ConnectionType.EVENT,),
                                     {"after": TEXT, "within_ms": POS_MS},
                                     {"stale_ms": POS_MS, "match": MATCH}),
    ObserverType.PERIODIC_CALL: ("call", True, (ConnectionType.CALL,),
                                 {"client": TEXT, "max_gap_ms": POS_MS},
                                 {"answer_within_ms": POS_MS}),
    ObserverType.THREADS: ("service", False, (Kind.SERVICE,), {"min": _POS_INT}, {}),
    ObserverType.PERIODIC_FRAME: ("frame", True, (ConnectionType.FRAME,), {},  # max_gap_ms: see _pdo_timing
                                  {"max_gap_ms": POS_MS, "min_gap_ms": POS_MS,
                                   "dlc": integer(0, 64, "a DLC")}),
    ObserverType.CONDITIONAL_FRAME: ("frame", True, (ConnectionType.FRAME,),
                                     {"after": TEXT, "within_ms": POS_MS},
                                     {"pair": choice(["none", "node", "sdo"]), "stale_ms": POS_MS}),
    ObserverType.HEARTBEAT: ("node", False, (Kind.CANOPEN_NODE,), {},
                             {"states": NAMES, "consumer_ms": POS_MS, "mandatory": FLAG}),
    ObserverType.EMCY: ("node", False, (Kind.CANOPEN_NODE,), {}, {}),
    ObserverType.BUS_STATE: ("bus", False, (Kind.BUS,), {},
                             {"max_error_rate": number(0.0, what="error frames per second", cap=MANY),
                              "silent_ms": POS_MS,
                              "max_load_percent": number(0.0, open_lo=True, what="a bus load in %",
                                                         cap=MANY),
                              "load_window_ms": POS_MS}),
    ObserverType.ALIVE: ("service", False, (Kind.SERVICE, Kind.BROKER), {}, {}),
    ObserverType.PROGRESS: ("service", False, (Kind.SERVICE,), {"within_ms": POS_MS}, {}),
    ObserverType.MEMORY: ("service", False, (Kind.SERVICE,), {"max_mb": number(0.0, open_lo=True, what="a size in MB", cap=MANY)}, {}),
    # a DBC message's signal (see _signal)
    ObserverType.SIGNAL_RANGE: ("frame", True, (ConnectionType.FRAME,), {"signal": TEXT},
                                {"min": number(), "max": number()}),
    ObserverType.SIGNAL_CHANGE: ("frame", True, (ConnectionType.FRAME,),
                                 {"signal": TEXT, "within_ms": POS_MS}, {}),
    ObserverType.MESSAGE_COUNTER: ("frame", True, (ConnectionType.FRAME,), {}, {"signal": TEXT}),
    ObserverType.NODE_GUARD: ("node", False, (Kind.CANOPEN_NODE,), {},
                              {"states": NAMES, "answer_ms": POS_MS}),
}
#: the observer types a model file may name (not the loader's implicit ones)
_USER_TYPES = [t.value for t in ObserverType if t in OBSERVER_SPECS]


def load_model(path: str | Path) -> Model:
    """Load and validate a model file. Raises :class:`ModelError` listing
    every problem."""
    path = Path(path)
    try:
        with path.open("rb") as file:  # read no more than the bound (a FIFO, /dev/zero)
            data = file.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ModelError([f"{path}: expected a readable model file, got {exc.strerror}"]) from exc
    if len(data) > MAX_BYTES:
        raise ModelError([f"{path}:1:1: document: expected a model file of at most {MAX_BYTES} "
                          "bytes, got more"])
    try:
        text = decode(data)
    except LoadProblem as exc:
        raise ModelError([_document_problem(str(path), exc)]) from None
    return parse_model(text, str(path), base_dir=path.parent)


def parse_model(text: str, source: str = "<model>", base_dir: Path | None = None) -> Model:
    if len(text) > MAX_BYTES:
        raise ModelError([f"{source}:1:1: document: expected a model of at most {MAX_BYTES} "
                          f"characters, got {len(text)}"])
    try:
        document, mark = load_located(text, source)
    except LoadProblem as exc:
        raise ModelError([_document_problem(source, exc)]) from None
    except yaml.YAMLError as exc:
        problem_mark = getattr(exc, "problem_mark", None)
        where = f"{problem_mark.line + 1}:{problem_mark.column + 1}" if problem_mark else "1:1"
        problem = getattr(exc, "problem", None) or str(exc)
        raise ModelError([f"{source}:{where}: document: expected valid YAML, got {problem}"]) from None
    return _Builder(source, base_dir or Path(".")).build(document, mark)


def _document_problem(source: str, exc: LoadProblem) -> str:
    return f"{source}:{exc.mark.line}:{exc.mark.col}: document: expected {exc.expected}, got {exc.got}"


class _Builder:
    def __init__(self, source: str, base_dir: Path) -> None:
        self.p = Problems(source)
        self.source = source
        self.base_dir = base_dir
        self.components: dict[str, Component] = {}
        self.component_marks: dict[str, Mark] = {}
        self.connections: dict[str, Connection] = {}
        self.connection_marks: dict[str, Mark] = {}
        self.observers: dict[str, Observer] = {}
        self.priors: dict[Kind, float] = dict(DEFAULT_PRIORS)
        self.repair_default = RepairSettings()
        self._pending_bus_refs: list[tuple[str, Mark, str]] = []
        self.implicit: set[str] = set()  # connections the loader made (NODE.heartbeat)
        # ids defined but left out for a problem of their own (reported once, there):
        # a reference to one is no second problem
        self.dropped: dict[str, set[Kind]] = {}
        self.dropped_connections: set[str] = set()
        self._known_lists: dict[tuple, str] = {}
        #: frame connections whose CAN id is a PDO of a node's device file: (node, pdoN, its parameters)
        self.pdo_of: dict[str, tuple[str, str, PdoParameters]] = {}
        #: a bus's DBC files to read once every component is: (bus, path, [(file, mark)])
        #: nodes' guarded_by masters, checked once every component is read
        self._pending_guards: list[tuple[str, Mark, str]] = []
        self._pending_dbc: list[tuple[str, str, list[tuple[str, Mark]]]] = []
        #: frame connections made of a DBC message: (file, message)
        self.dbc_of: dict[str, tuple[str, dbc.DbcMessage]] = {}

    # -- top level --------------------------------------------------------
    def build(self, document: Any, mark: Mark) -> Model:
        root = as_map(self.p, document, mark, "document", "a mapping of model sections")
        if root is None:
            raise ModelError(self.p.lines())
        top = Fields(self.p, root, "", SECTIONS)
        name = top.get("name", TEXT, default=Path(self.source).stem)
        settle_ms = top.get("settle_ms", POS_MS)
        defaults = top.mapping("defaults")
        if defaults is not None:
            self._defaults(defaults)
        for section in root:  # in the file's order: the first definition of an id stands
            if section in KIND_SECTION:
                self._components(top, section, KIND_SECTION[section])
        self._dbc_frames()
        self._implicit_connections()
        raw_connections = top.mapping("connections")
        pending_inputs = self._connections(raw_connections) if raw_connections else {}
        self._resolve_inputs(pending_inputs)
        check_cob_ids(self.p, self.components, self.connections, self.connection_marks,
                      self.implicit)
        self._check_strong_cycles()
        observers = top.mapping("observers")
        if observers is not None:
            self._observers(observers)
        self._dbc_observers()
        self._foreign_transmitters()
        if self.p:
            raise ModelError(self.p.lines())
        return Model(
            name=name,
            components=MappingProxyType(self.components),
            connections=MappingProxyType(self.connections),
            observers=MappingProxyType(self.observers),
            settle_ms=settle_ms,
            source=self.source,
            warnings=tuple(self.p.warnings()),
        )

    def _defaults(self, mapping: LMap) -> None:
        f = Fields(self.p, mapping, "defaults", ("repair", "priors"))
        repair = f.mapping("repair")
        if repair is not None:
            self.repair_default = self._repair(repair, "defaults.repair", RepairSettings())
        priors = f.mapping("priors")
        if priors is not None:
            pf = Fields(self.p, priors, "defaults.priors", [k.value for k in Kind])
            for kind in Kind:
                self.priors[kind] = pf.get(kind.value, PROB, default=self.priors[kind])

    def _repair(self, mapping: LMap, path: str, base: RepairSettings) -> RepairSettings:
        f = Fields(self.p, mapping, path, ("stop_delays_s", "start_timeout_s", "rate_limit", "safe_state"))
        delays = base.stop_delays_s
        if f.has("stop_delays_s"):
            raw = f.raw("stop_delays_s")
            if (isinstance(raw, list) and len(raw) == 2
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= DAY_S
                            for v in raw)):
                delays = (float(raw[0]), float(raw[1]))
            else:
                self.p.add(f.mark("stop_delays_s"), f.sub("stop_delays_s"),
                           f"two times in s, each 0..{DAY_S} (after SIGINT, after SIGTERM)", raw)
        start_timeout = f.get("start_timeout_s", POS_S,
                              default=base.start_timeout_s)
        rate = base.rate_limit
        rate_map = f.mapping("rate_limit")
        if rate_map is not None:
            rf = Fields(self.p, rate_map, f.sub("rate_limit"), ("burst", "interval_s"))
            rate = RateLimit(rf.get("burst", _POS_INT, default=rate.burst),
                             rf.get("interval_s", POS_S,
                                    default=rate.interval_s))
        safe = f.argv("safe_state", default=base.safe_state)
        if f.has("safe_state"):
            self._check_program(f, "safe_state", safe, {})
        return RepairSettings(delays, start_timeout, rate, safe)

    def _duplicates(self, mapping: LMap, section: str, expected: str) -> None:
        for key, mark in mapping.duplicate_keys:
            self.p.add_text(mark, f"{section}.{key}", expected,
                            f"{key!r}, already defined at line {mapping.key_marks[key].line}")

    # -- components -----------------------------------------------------
    def _components(self, top: Fields, section: str, kind: Kind) -> None:
        mapping = top.mapping(section)
        if mapping is None:
            return
        self._duplicates(mapping, section, "a component id used once")
        for cid, body, key_mark, value_mark in _items(mapping):
            path = f"{section}.{cid}"
            if not isinstance(cid, str) or not cid:
                self.p.add(key_mark, path, "a component name", cid)
                continue
            if cid in self.components:
                self.p.add_text(key_mark, path, "a component id used once",
                           f"{cid!r}, already defined at line {self.component_marks[cid].line}")
                self.dropped.setdefault(cid, set()).add(kind)
                continue
            if body is None:
                body = LMap()
                body.mark, body.key_marks, body.value_marks, body.duplicate_keys = value_mark, {}, {}, []
            body = as_map(self.p, body, value_mark, path)
            if body is None:
                self.dropped.setdefault(cid, set()).add(kind)
                continue
            f = Fields(self.p, body, path, COMMON_KEYS + KIND_KEYS[kind])
            prior = f.get("prior", PROB, default=self.priors[kind])
            fault_mode = FaultMode(f.get("fault_mode", choice([m.value for m in FaultMode]),
                                         default=DEFAULT_FAULT_MODES[kind].value))
            modes = self._modes(f, kind, prior)
            if f.has("modes") and modes:
                prior = max(m.prior for m in modes)
            repair_map = f.mapping("repair")
            repair = (self._repair(repair_map, f.sub("repair"), self.repair_default)
                      if repair_map is not None else self.repair_default)
            params = self._params(kind, f)
            params["description"] = f.get("description", TEXT)
            self.components[cid] = Component(cid, kind, prior, fault_mode, repair,
                                             MappingProxyType(params), modes)
            self.component_marks[cid] = key_mark

    def _modes(self, f: Fields, kind: Kind, prior: float) -> tuple[Mode, ...]:
        """A component's ``modes`` (name -> prior, outputs, seen_by,
        restart); the old ``fault_mode`` alone gives its one mode (empty
        here); neither: the kind's defaults."""
        mapping = f.mapping("modes")
        if mapping is None:
            if f.has("fault_mode") or f.has("modes"):
                return ()
            return default_modes(kind, prior)
        if f.has("fault_mode"):
            self.p.add(f.mark("fault_mode"), f.sub("fault_mode"),
                       "fault_mode or modes, not both", f.raw("fault_mode"))
        if f.has("prior"):
            self.p.add(f.mark("prior"), f.sub("prior"),
                       "prior per mode where modes are given", f.raw("prior"))
        types = _USER_TYPES
        modes: list[Mode] = []
        for name, body, _, mark in _items(mapping):
            path = f"{f.sub('modes')}.{name}"
            body = as_map(self.p, body, mark, path)
            if body is None:
                continue
            mf = Fields(self.p, body, path, MODE_KEYS)
            seen = mf.get("seen_by", NAMES, default=())
            bad = [t for t in seen if t not in types]
            if bad:
                self.p.add(mf.mark("seen_by"), mf.sub("seen_by"),
                           f"observer types ({', '.join(types)})", bad[0])
            modes.append(Mode(str(name), mf.get("prior", PROB, required=True, default=prior),
                              mf.get("outputs", choice(["fail", "free"]), default="free") == "fail",
                              frozenset(ObserverType(t) for t in seen if t in types),
                              mf.get("restart", FLAG, default=True)))
        if not modes:
            self.p.add_text(f.mark("modes"), f.sub("modes"), "at least one mode", "an empty mapping")
        return tuple(modes)

    def _params(self, kind: Kind, f: Fields) -> dict[str, Any]:
        if kind in (Kind.SERVICE, Kind.BROKER):
            env = f.get("env", ENV, default={})
            run = f.argv("run")
            cwd = f.get("cwd", TEXT)
            self._check_program(f, "run", run, env, cwd)
            common = {"run": run, "backend": self._backend(f, run), "unit": f.get("unit", TEXT),
                      "cwd": cwd, "env": MappingProxyType(env)}
        if kind is Kind.SERVICE:
            return {**common, "pid_file": f.get("pid_file", TEXT),
                    "match": f.get("match", TEXT), "ready_event": f.get("ready_event", TEXT),
                    "on_agent_exit": f.get("on_agent_exit", choice(["keep", "stop"]), default="keep"),
                    "user": f.get("user", TEXT)}
        if kind is Kind.BROKER:
            return {"host": f.get("host", TEXT, default="127.0.0.1"),
                    "port": f.get("port", PORT, default=1883), **common}
        if kind is Kind.BUS:
            options = f.mapping("options")
            return {"interface": f.get("interface", TEXT, required=True),
                    "channel": f.get("channel", Check("a channel name or a number 0..1000000",
                                                      _channel), required=True),
                    "bitrate": f.get("bitrate", BITRATE,
                                     default=500_000),
                    "fd": f.get("fd", FLAG, default=False),
                    "restart_ms": f.get("restart_ms", integer(0, None, "a time in ms", cap=DAY_MS)),
                    "options": MappingProxyType(self._options(options, f.sub("options"))),
                    "dbc": self._dbc_later(f)}
        if kind is Kind.CAN_NODE:
            return {"bus": self._ref_later(f, "bus")}
        # CANopen node
        node_id = f.get("node_id", integer(1, 127, "a node id"), required=True)
        heartbeat_ms = f.get("heartbeat_ms", integer(0, 65535, "a heartbeat period in ms"),
                             default=0)
        eds = f.get("eds", TEXT)
        sdo = tuple(self._sdo_list(f))
        device = self._device_file(f, eds, node_id, sdo)
        return {"node_id": node_id, "bus": self._ref_later(f, "bus"),
                "eds": str(self.base_dir / eds) if eds else None,
                "pdos": MappingProxyType(dict(device.pdos)),
                **self._guarding(f, device),
                "heartbeat_ms": heartbeat_ms,
                "reset": f.get("reset", choice(["node", "communication"]), default="node"),
                "sdo": sdo,
                "emulate": f.get("emulate", FLAG, default=False),
                "boot_timeout_ms": f.get("boot_timeout_ms", POS_MS, default=2000.0)}

    def _device_file(self, f: Fields, eds: str | None, node_id: int | None,
                     sdo: tuple[SdoWrite, ...]) -> device_files.DeviceFile:
        """The node's EDS or DCF (loaded here, so that ``model check`` finds
        a broken one), the model's SDO writes to its PDOs on top; a file
        that does not load is a problem at ``eds``."""
        if eds is None:
            return device_files.DeviceFile(device_files.with_writes({}, sdo))
        if not os.path.isfile(self.base_dir / eds):  # False on any OSError
            self.p.add(f.mark("eds"), f.sub("eds"), f"an EDS file (relative to {self.base_dir})", eds)
            return device_files.DeviceFile({})
        try:
            device = device_files.read_device_file(str(self.base_dir / eds), node_id or 1)
        except device_files.DeviceFileProblem as exc:
            where = f"{eds}:{exc.line}" if exc.line is not None else eds
            self.p.add_text(f.mark("eds"), f.sub("eds"), "an EDS or DCF file that canopen imports",
                            f"{where}: {exc.reason}")
            return device_files.DeviceFile({})
        made_for = device.commissioned_node_id
        if made_for is not None and node_id is not None and made_for != node_id:
            self.p.add_text(f.mark("eds"), f.sub("eds"), f"a DCF for node_id {node_id}",
                            f"{eds}, made for node_id {made_for} (its DeviceComissioning NodeID)")
        return replace(device, pdos=device_files.with_writes(device.pdos, sdo))

    def _guarding(self, f: Fields, device: device_files.DeviceFile) -> dict[str, Any]:
        """Node guarding (CiA 301): the master that guards the node, its
        guard time and life time factor (the model's, else the device
        file's; 0x100C and 0x100D)."""
        master = f.get("guarded_by", TEXT)
        if master is not None:
            self._pending_guards.append((master, f.mark("guarded_by"), f.sub("guarded_by")))
        return {"guarded_by": master,
                "guard_ms": f.get("guard_ms", integer(0, 65535, "a guard time in ms"),
                                  default=device.guard_ms),
                "life_factor": f.get("life_factor", integer(0, 255, "a life time factor"),
                                     default=device.life_factor)}

    def _options(self, options: LMap | None, path: str) -> dict[str, Any]:
        out = {}
        for key, value, key_mark, value_mark in _items(options or LMap()):
            if not isinstance(key, str) or not key:
                self.p.add(key_mark, path, "python-can keyword arguments (names)", key)
            elif not _scalar_option(value):
                self.p.add(value_mark, f"{path}.{key}", "a string, a finite number, true or false",
                           value)
            else:
                out[key] = value
        return out

    def _backend(self, f: Fields, run: tuple[str, ...] | None) -> str:
        """A service's or a broker's: ``process`` if it has ``run``,
        ``systemd`` if it has ``unit``, else ``observe``."""
        default = Backend.PROCESS.value if run else (
            Backend.SYSTEMD.value if f.has("unit") else Backend.OBSERVE.value)
        backend = f.get("backend", choice([b.value for b in Backend]), default=default)
        if backend == Backend.PROCESS.value and run is None and not f.has("run"):
            self.p.add(f.m.mark, f.sub("run"), "a command as a list of strings (argv, no shell) "
                       "for backend process", MISSING)
        if backend == Backend.SYSTEMD.value and not f.has("unit"):
            self.p.add(f.m.mark, f.sub("unit"), "a systemd unit name for backend systemd", MISSING)
        return backend

    def _check_program(self, f: Fields, key: str, argv: tuple[str, ...] | None,
                       env: dict[str, str], cwd: str | None = None) -> None:
        """Warns of a program the agent will not find when it runs the
        command: neither absolute (or relative to the service's ``cwd``) nor
        on PATH (the service's own, if its env sets one, else candiag's)."""
        if not argv:
            return
        program = argv[0]
        if "/" in program:
            path = os.path.join(cwd or "", program)  # an absolute program stays itself
            found = (os.path.isabs(program) or cwd is not None) and os.path.isfile(path) \
                and os.access(path, os.X_OK)
        else:
            found = shutil.which(program, path=env.get("PATH", os.environ.get("PATH", os.defpath))) \
                is not None
        if not found:
            mark = list_marks(f.raw(key), f.mark(key))[0]
            self.p.warn(mark, f"{f.sub(key)}[0]", "an executable program, absolute or on PATH", program)

    def _ref_later(self, f: Fields, key: str) -> str | None:
        value = f.get(key, TEXT, required=True)
        if value is not None:
            self._pending_bus_refs.append((value, f.mark(key), f.sub(key)))
        return value

    def _sdo_list(self, f: Fields) -> list[SdoWrite]:
        raw = f.raw("sdo")
        if raw is MISSING or raw is None:
            return []
        if not isinstance(raw, list):
            self.p.add(f.mark("sdo"), f.sub("sdo"), "a list of SDO writes", raw)
            return []
        writes = []
        for i, (item, mark) in enumerate(zip(raw, list_marks(raw, f.mark("sdo")))):
            path = f"{f.sub('sdo')}[{i}]"
            item = as_map(self.p, item, mark, path, "an SDO write {index, subindex, value}")
            if item is None:
                continue
            sf = Fields(self.p, item, path, ("index", "subindex", "value", "size"))
            index = sf.get("index", integer(0x1000, 0xFFFF, "an object index"), required=True)
            sub = sf.get("subindex", integer(0, 255, "a subindex"), default=0)
            value = sf.raw("value")
            size = sf.get("size", choice_int((1, 2, 4, 8)))
            if not _sdo_value(value, size or 8):
                self.p.add(sf.mark("value") if value is not MISSING else item.mark, f"{path}.value",
                           f"an integer that fits in {size or 8} bytes, a finite number or a string",
                           value)
                continue
            if index is not None:
                writes.append(SdoWrite(index, sub, value, size))
        return writes

    # -- connections ------------------------------------------------------
    def _implicit_connections(self) -> None:
        for ref, mark, path in self._pending_bus_refs:
            self._expect_kind(ref, mark, path, (Kind.BUS,), "a bus")
        for ref, mark, path in self._pending_guards:
            self._expect_kind(ref, mark, path, (Kind.SERVICE,), "a service (the NMT master)")
        node_ids: dict[tuple[str, int], str] = {}
        for cid, comp in self.components.items():
            if comp.kind is not Kind.CANOPEN_NODE:
                continue
            node_id, bus = comp.params["node_id"], comp.params["bus"]
            if node_id is None:
                continue
            other = node_ids.get((bus, node_id))
            if other is not None:
                self.p.add_text(self.component_marks[cid], f"nodes.{cid}.node_id",
                                f"a node id not used by another node on bus {bus}",
                                f"{node_id}, already used by {other}")
            node_ids[(bus, node_id)] = cid
            hb = f"{cid}.heartbeat"
            self.connections[hb] = Connection(
                hb, ConnectionType.FRAME, cid, (), False, (), via=bus,
                cob_id=canopen_ids.hb_cob_id(node_id))
            self.connection_marks[hb] = self.component_marks[cid]
            self.implicit.add(hb)

    def _foreign_transmitters(self) -> None:
        """Each bus gets its implicit foreign transmitter (after everything
        the file names: the file cannot refer to it). A periodic frame
        observer with a rate or DLC bound suspects it too: frames faster, or
        of a DLC, than the producer ever sends may be another's. One with a
        rate bound gets a twin on the foreign transmitter, ``OID.foreign``,
        that is violated by frames beside the producer's intact cadence
        (observers/cadence.py): evidence against the foreign transmitter
        alone."""
        for cid, comp in list(self.components.items()):
            if comp.kind is Kind.BUS and foreign_id(cid) not in self.components:
                self.components[foreign_id(cid)] = Component(
                    foreign_id(cid), Kind.CAN_NODE, FOREIGN_PRIOR, FaultMode.WEAK, self.repair_default,
                    MappingProxyType({"bus": cid, "backend": Backend.OBSERVE.value, "implicit": True,
                                      "description": FOREIGN_DESCRIPTION}))
        for oid, obs in list(self.observers.items()):
            if obs.type is not ObserverType.PERIODIC_FRAME or obs.connection is None or \
                    (obs.params.get("min_gap_ms") is None and obs.params.get("dlc") is None):
                continue
            fid = foreign_id(self.connections[obs.connection].via or "")
            if self.components.get(fid) is None or not self.components[fid].implicit:
                continue
            self.observers[oid] = replace(obs, suspects=(fid,))
            twin = f"{oid}.foreign"
            if obs.params.get("min_gap_ms") is not None and twin not in self.observers:
                self.observers[twin] = Observer(twin, ObserverType.FOREIGN_FRAMES, component=fid,
                                                params=MappingProxyType({
                    "frame": obs.connection, "of": oid, "max_gap_ms": obs.params["max_gap_ms"],
                    "min_gap_ms": obs.params["min_gap_ms"], "implicit": True,
                    **self._silent_in(self.connections[obs.connection]),
                    "description": f"frames beside {obs.connection}'s cadence (another transmitter)"}))

    def _silent_in(self, conn: Connection) -> dict[str, Any]:
        """Where a CANopen node produces the frame: the node and the NMT
        states in which it never sends it (CiA 301: nothing but its boot-up
        while booting, nothing but heartbeats when stopped, no PDO outside
        operational); frames there are another's."""
        node = self.components.get(conn.producer)
        if node is None or node.kind is not Kind.CANOPEN_NODE or conn.cob_id is None:
            return {}
        silent = [NMTState.BOOTUP.value, NMTState.STOPPED.value]
        named = canopen_ids.split(conn.cob_id)
        if conn.cob_id != canopen_ids.SYNC and (named is None or named[0].startswith(("tpdo", "rpdo"))):
            silent.append(NMTState.PRE_OPERATIONAL.value)  # process data: operational only
        return {"node": node.id, "silent_in": tuple(silent)}

    def _expect_kind(self, ref: str, mark: Mark, path: str, kinds: tuple[Kind, ...], what: str) -> bool:
        comp = self.components.get(ref)
        if self.dropped.get(ref, set()) & set(kinds):
            return comp is not None and comp.kind in kinds  # its definition's problem is reported
        if comp is None:
            self.p.add(mark, path, f"one of the known {_plural(kinds)} ({self._known(kinds)})", ref)
            return False
        if comp.kind not in kinds:
            self.p.add_text(mark, path, what, f"{comp.kind.value} {ref!r}")
            return False
        return True

    def _known(self, kinds: tuple) -> str:
        """The known components of these kinds or connections of these
        types, listed once per model: asked only once the components (the
        connections) are all read."""
        if kinds not in self._known_lists:
            if isinstance(kinds[0], ConnectionType):
                names = [c for c, conn in self.connections.items() if conn.type in kinds]
            else:
                names = [c for c, comp in self.components.items() if comp.kind in kinds]
            self._known_lists[kinds] = known(names)
        return self._known_lists[kinds]

    def _expect_component(self, ref: str, mark: Mark, path: str) -> bool:
        if ref in self.components:
            return True
        if ref not in self.dropped:  # else its definition's problem is reported
            self.p.add(mark, path, f"one of the known components ({self._known(tuple(Kind))})", ref)
        return False

    def _connections(self, mapping: LMap) -> dict[str, tuple[Any, Mark, str]]:
        pending: dict[str, tuple[Any, Mark, str]] = {}
        types = [t.value for t in ConnectionType]
        self._duplicates(mapping, "connections", "a connection id used once")
        for cid, body, key_mark, value_mark in _items(mapping):
            path = f"connections.{cid}"
            if not isinstance(cid, str) or not cid:
                self.p.add(key_mark, path, "a connection name", cid)
                continue
            if cid in self.connections:
                self.p.add_text(key_mark, path, "a connection id used once",
                           f"{cid!r}, already defined at line {self.connection_marks[cid].line}")
                continue
            body = as_map(self.p, body, value_mark, path)
            if body is None:
                self.dropped_connections.add(cid)
                continue
            f = Fields(self.p, body, path, ("type", "from", "to", "via", "bus", "topic", "cob_id",
                                            "mask", "extended", "inputs", "strong", "description"))
            ctype_raw = f.get("type", choice(types), required=True)
            producer = f.get("from", TEXT, required=True)
            consumers = f.get("to", NAMES, default=())
            ok = ctype_raw is not None and producer is not None
            if producer is not None:
                ok = self._expect_component(producer, f.mark("from"), f.sub("from")) and ok
            to_marks = list_marks(f.raw("to"), f.mark("to")) or [f.mark("to")] * len(consumers)
            for consumer, mark in zip(consumers, to_marks):
                ok = self._expect_component(consumer, mark, f.sub("to")) and ok
            if not ok:
                self.dropped_connections.add(cid)
                continue
            ctype = ConnectionType(ctype_raw)
            strong = f.get("strong", FLAG, default=ctype.strong_by_default)
            via = self._via(f, ctype, producer)
            cob_id, extended, mask = None, False, None
            if ctype is ConnectionType.FRAME:
                extended = f.get("extended", FLAG, default=False)
                cob_id = self._cob_id(f, producer, extended)
                pdo = self._pdo(cid, f, producer) if cob_id is not None else None
                if pdo is not None:
                    cob_id, extended = pdo.cob_id, pdo.extended
                mask = f.get("mask", integer(0, 0x1FFFFFFF, "a CAN id mask"))
            else:
                for key in ("cob_id", "mask", "extended"):
                    if f.has(key):
                        self.p.add(f.m.key_marks[key], f.sub(key), "no CAN fields on a " + ctype.value, key)
            if len(set(consumers)) != len(consumers):
                twice = sorted({c for c in consumers if consumers.count(c) > 1})
                self.p.add_text(f.mark("to"), f.sub("to"), "each consumer once",
                                ", ".join(repr(c) for c in twice) + " more than once")
            if producer in consumers:
                self.p.add(f.mark("to"), f.sub("to"), "consumers other than the producer", producer)
            self.connections[cid] = Connection(
                cid, ctype, producer, tuple(consumers), strong, (), via=via,
                topic=f.get("topic", TEXT), cob_id=cob_id, mask=mask, extended=extended)
            self.connection_marks[cid] = key_mark
            if f.has("inputs"):
                pending[cid] = (f.raw("inputs"), f.mark("inputs"), f.sub("inputs"))
        return pending

    def _via(self, f: Fields, ctype: ConnectionType, producer: str) -> str | None:
        if ctype is ConnectionType.FRAME:
            if f.has("via"):
                self.p.add(f.m.key_marks["via"], f.sub("via"), "bus (frames travel on a bus)", "via")
            bus = f.get("bus", TEXT)
            if bus is None and not f.has("bus"):
                bus = self.components[producer].params.get("bus")
                if bus is None:
                    self.p.add(f.m.mark, f.sub("bus"), "the bus the frame travels on "
                               f"({producer} is on none)", MISSING)
                return bus
            if bus is not None and not self._expect_kind(bus, f.mark("bus"), f.sub("bus"),
                                                         (Kind.BUS,), "a bus"):
                return None
            return bus
        if f.has("bus"):
            self.p.add(f.m.key_marks["bus"], f.sub("bus"), f"via (a {ctype.value} travels via a broker)", "bus")
        via = f.get("via", TEXT)
        if via is not None and not self._expect_kind(via, f.mark("via"), f.sub("via"),
                                                     (Kind.BROKER,), "a broker"):
            return None
        return via

    def _cob_id(self, f: Fields, producer: str, extended: bool) -> int | None:
        raw = f.raw("cob_id")
        if raw is MISSING:
            self.p.add(f.m.mark, f.sub("cob_id"), "a CAN id or a CANopen object name (e.g. tpdo1)", MISSING)
            return None
        if isinstance(raw, str):
            node, _, obj = raw.rpartition(".")
            node = node or producer
            comp = self.components.get(node)
            if obj not in canopen_ids.ALL or comp is None or comp.kind is not Kind.CANOPEN_NODE:
                names = ", ".join(canopen_ids.ALL)
                self.p.add(f.mark("cob_id"), f.sub("cob_id"),
                           f"a CAN id or [node.]object with object one of {names} of a CANopen node", raw)
                return None
            if comp.params["node_id"] is None:
                return None
            return canopen_ids.cob_id(obj, comp.params["node_id"])
        limit = 0x1FFFFFFF if extended else 0x7FF
        if isinstance(raw, bool) or not isinstance(raw, int) or not 0 <= raw <= limit:
            what = "an extended CAN id (0..0x1FFFFFFF)" if extended else \
                "a standard CAN id (0..0x7FF; set extended: true for 29-bit ids)"
            self.p.add_text(f.mark("cob_id"), f.sub("cob_id"), what,
                            f"0x{raw:X}" if isinstance(raw, int) and not isinstance(raw, bool) else describe(raw))
            return None
        return raw

    def _pdo(self, cid: str, f: Fields, producer: str) -> PdoParameters | None:
        """The PDO that ``cob_id: [node.]tpdoN`` (or rpdoN) names, where the
        node's EDS, DCF or SDO writes describe it (else the predefined
        connection set's id stands); one not valid is a warning."""
        raw = f.raw("cob_id")
        if not isinstance(raw, str):
            return None
        node, _, obj = raw.rpartition(".")
        node = node or producer
        pdo = self.components[node].params["pdos"].get(obj)
        if pdo is None:
            return None
        if not pdo.valid:
            self.p.warn(f.mark("cob_id"), f.sub("cob_id"),
                        f"a valid PDO (bit 31 of 0x{device_files.PDO_RECORDS[obj]:04X} sub 1 is set "
                        f"in the EDS of {node}, and no sdo write of the model clears it)", raw)
        self.pdo_of[cid] = (node, obj, pdo)
        return pdo

    def _resolve_inputs(self, pending: dict[str, tuple[Any, Mark, str]]) -> None:
        consumed: dict[str, list[str]] = {}
        for conn in self.connections.values():
            for consumer in conn.consumers:
                consumed.setdefault(consumer, []).append(conn.id)
        for cid, conn in list(self.connections.items()):
            own = consumed.get(conn.producer, [])
            if cid in pending:
                raw, mark, path = pending[cid]
                try:
                    names = NAMES.convert(raw) if raw is not None else ()
                except ValueError:
                    self.p.add(mark, path, "a connection name or a list of them", raw)
                    continue
                marks = list_marks(raw, mark) or [mark] * len(names)
                for name, item_mark in zip(names, marks):
                    if name not in own and name not in self.dropped_connections:
                        self.p.add(item_mark, path, f"a connection that {conn.producer} consumes "
                                   f"({known(own)})", name)
                inputs = tuple(n for n in names if n in own)
            elif conn.id.endswith(".heartbeat") and conn.producer in self.components \
                    and self.components[conn.producer].kind is Kind.CANOPEN_NODE:
                inputs = ()
            else:
                inputs = tuple(own)
            self.connections[cid] = _replace_inputs(conn, inputs)

    def _check_strong_cycles(self) -> None:
        deps: dict[str, set[str]] = {}
        via_conn: dict[tuple[str, str], str] = {}
        for conn in self.connections.values():
            if conn.strong:
                for consumer in conn.consumers:
                    deps.setdefault(consumer, set()).add(conn.producer)
                    via_conn.setdefault((consumer, conn.producer), conn.id)
        color: dict[str, int] = {}
        reported: set[frozenset[str]] = set()

        def visit(node: str, stack: list[str]) -> None:
            color[node] = 1
            stack.append(node)
            for nxt in sorted(deps.get(node, ())):
                if color.get(nxt) == 1:
                    cycle = stack[stack.index(nxt):] + [nxt]
                    key = frozenset(cycle)
                    if key not in reported:
                        reported.add(key)
                        conn = via_conn[(cycle[-2], cycle[-1])]
                        self.p.add_text(self.connection_marks[conn], f"connections.{conn}",
                                        "no cycle of strong dependencies",
                                        " -> ".join(cycle))
                elif color.get(nxt) is None:
                    visit(nxt, stack)
            stack.pop()
            color[node] = 2

        for node in sorted(deps):
            if color.get(node) is None:
                visit(node, [])

    # -- observers --------------------------------------------------------
    def _observers(self, mapping: LMap) -> None:
        types = _USER_TYPES
        self._duplicates(mapping, "observers", "an observer id used once")
        for oid, body, key_mark, value_mark in _items(mapping):
            path = f"observers.{oid}"
            if not isinstance(oid, str) or not oid:
                self.p.add(key_mark, path, "an observer name", oid)
                continue
            body = as_map(self.p, body, value_mark, path)
            if body is None:
                continue
            raw_type = body.get("type", MISSING)
            if raw_type not in types:
                self.p.add(body.value_marks.get("type", body.mark), f"{path}.type",
                           "one of " + ", ".join(types), raw_type)
                continue
            otype = ObserverType(raw_type)
            target_key, on_connection, allowed, required, optional = OBSERVER_SPECS[otype]
            f = Fields(self.p, body, path,
                       ("type", "description", target_key, *required, *optional))
            target = f.get(target_key, TEXT, required=True)
            params: dict[str, Any] = {}
            for key, check in required.items():
                params[key] = f.get(key, check, required=True)
            for key, check in optional.items():
                params[key] = f.get(key, check)
            params["description"] = f.get("description", TEXT)
            if target is None:
                continue
            observer = self._observer(oid, otype, f, target_key, target, on_connection, allowed, params)
            if observer is not None:
                self.observers[oid] = observer

    def _observer(self, oid: str, otype: ObserverType, f: Fields, target_key: str, target: str,
                  on_connection: bool, allowed: tuple, params: dict[str, Any]) -> Observer | None:
        mark = f.mark(target_key)
        path = f.sub(target_key)
        if on_connection:
            if not self._expect_connection(target, mark, path, allowed):
                return None
            conn = self.connections[target]
            extra: tuple[str, ...] = ()
            if otype in (ObserverType.CONDITIONAL_EVENT, ObserverType.CONDITIONAL_FRAME):
                after = params.get("after")
                if after is not None and not self._expect_connection(after, f.mark("after"), f.sub("after"), allowed):
                    return None
            if otype is ObserverType.PERIODIC_CALL:
                client = params.get("client")
                if client is None:
                    return None
                if client not in conn.consumers:
                    self.p.add(f.mark("client"), f.sub("client"),
                               f"a consumer of {target} ({known(conn.consumers)})", client)
                    return None
                extra = (client,)
            if otype in SIGNAL_OBSERVERS and not self._signal(otype, f, target, params):
                return None
            if otype is ObserverType.PERIODIC_FRAME:
                self._pdo_timing(f, target, params)
                lo, hi = params.get("min_gap_ms"), params.get("max_gap_ms")
                if lo is not None and hi is not None and lo >= hi:
                    self.p.add(f.mark("min_gap_ms"), f.sub("min_gap_ms"),
                               f"a time below max_gap_ms ({hi:g})", lo)
            return Observer(oid, otype, connection=target, extra=extra, params=MappingProxyType(params))
        if not self._expect_kind(target, mark, path, allowed, _article(allowed)):
            return None
        if otype is ObserverType.HEARTBEAT:
            return self._heartbeat(oid, f, target, params)
        if otype is ObserverType.NODE_GUARD:
            return self._node_guard(oid, f, target, params)
        return Observer(oid, otype, component=target, params=MappingProxyType(params))

    def _pdo_timing(self, f: Fields, frame: str, params: dict[str, Any]) -> None:
        """A periodic frame observer's ``max_gap_ms`` (required) and
        ``min_gap_ms`` where the model gives none: from the event timer and
        the inhibit time of an event-driven TPDO in the node's device file."""
        if f.has("max_gap_ms"):
            return
        node, obj, pdo = self.pdo_of.get(frame, (None, None, None))
        if pdo is None:
            self.p.add(f.m.mark, f.sub("max_gap_ms"), POS_MS.expected, MISSING)
            return
        if not pdo.event_driven or not pdo.event_ms:
            self.p.add_text(f.m.mark, f.sub("max_gap_ms"), POS_MS.expected,
                            f"nothing, and {obj} of {node} has no event timer to derive it from "
                            f"(transmission type {pdo.transmission_type}, event timer "
                            f"{pdo.event_ms or 0} ms)")
            return
        params["max_gap_ms"] = CYCLE_TOLERANCE * pdo.event_ms
        if not f.has("min_gap_ms") and pdo.inhibit_ms:
            params["min_gap_ms"] = pdo.inhibit_ms / 2

    # -- DBC files ----------------------------------------------------------
    def _dbc_later(self, f: Fields) -> tuple[str, ...]:
        """A bus's ``dbc`` files, read once every component is known."""
        names = f.get("dbc", NAMES, default=())
        if names:
            marks = list_marks(f.raw("dbc"), f.mark("dbc")) or [f.mark("dbc")]
            self._pending_dbc.append((f.path.split(".", 1)[1], f.sub("dbc"), list(zip(names, marks))))
        return tuple(str(self.base_dir / name) for name in names)

    def _dbc_frames(self) -> None:
        """Each message of a bus's DBC files becomes a frame connection
        ``BUS.MESSAGE`` from its (first) sender, a CAN node of that bus
        unless the model defines it; its receivers the model has consume
        it. A message without a sender is left out, with a warning."""
        read: list[tuple[str, str, Mark, list[dbc.DbcMessage]]] = []
        for bus, path, files in self._pending_dbc:
            for name, mark in files:
                try:
                    read.append((bus, name, mark, dbc.read_dbc(str(self.base_dir / name))))
                except dbc.DbcProblem as exc:
                    self.p.add_text(mark, path, "a DBC file that cantools reads", f"{name}: {exc}")
        for bus, name, mark, messages in read:
            for msg in messages:
                if msg.senders and msg.senders[0] not in self.components \
                        and msg.senders[0] not in self.dropped:
                    self.components[msg.senders[0]] = Component(
                        msg.senders[0], Kind.CAN_NODE, self.priors[Kind.CAN_NODE],
                        DEFAULT_FAULT_MODES[Kind.CAN_NODE], self.repair_default,
                        MappingProxyType({"bus": bus, "description": f"a sender in {name}"}))
                    self.component_marks[msg.senders[0]] = mark
        for bus, name, mark, messages in read:
            unsent = [msg.name for msg in messages if not msg.senders]
            if unsent:
                self.p.warn(mark, f"buses.{bus}.dbc", f"messages with a sender in {name} "
                            "(those without one are not in the model)", ", ".join(unsent))
            for msg in messages:
                sender = msg.senders[0] if msg.senders else None
                if sender is None or not self._expect_kind(
                        sender, mark, f"buses.{bus}.dbc", (Kind.CAN_NODE, Kind.CANOPEN_NODE,
                                                           Kind.SERVICE), "a sender that is a node or a service"):
                    continue
                elsewhere = self.components[sender].params.get("bus")
                if elsewhere not in (None, bus):
                    self.p.add_text(mark, f"buses.{bus}.dbc", f"senders on bus {bus}",
                                    f"{sender} of {msg.name} in {name}, on bus {elsewhere}")
                    continue
                cid = f"{bus}.{msg.name}"
                if cid in self.connections:
                    self.p.add_text(mark, f"buses.{bus}.dbc", "a message name used once on a bus",
                                    f"{msg.name!r} in {name}, already at line {self.connection_marks[cid].line}")
                    continue
                consumers = tuple(r for r in msg.receivers if r in self.components and r != sender)
                self.connections[cid] = Connection(
                    cid, ConnectionType.FRAME, sender, consumers, False, (), via=bus,
                    cob_id=msg.frame_id, extended=msg.extended)
                self.connection_marks[cid] = mark
                self.dbc_of[cid] = (name, msg)

    def _dbc_observers(self) -> None:
        """A periodic frame observer ``BUS.MESSAGE.cycle`` for each DBC
        message with a ``GenMsgCycleTime``, where the model has none of its
        own on that frame: at most CYCLE_TOLERANCE cycles apart, with the
        message's length as its DLC."""
        watched = {o.connection for o in self.observers.values()
                   if o.type is ObserverType.PERIODIC_FRAME}
        for cid, (name, msg) in self.dbc_of.items():
            oid = f"{cid}.cycle"
            if msg.cycle_ms and cid not in watched and oid not in self.observers:
                self.observers[oid] = Observer(oid, ObserverType.PERIODIC_FRAME, connection=cid,
                                               params=MappingProxyType({
                    "max_gap_ms": CYCLE_TOLERANCE * msg.cycle_ms, "dlc": msg.length,
                    "description": f"GenMsgCycleTime {msg.cycle_ms} ms in {name}"}))

    def _signal(self, otype: ObserverType, f: Fields, frame: str, params: dict[str, Any]) -> bool:
        """A signal observer's signal, from the DBC message of its frame:
        its layout (and its multiplexer's, where it is multiplexed) for the
        observer to decode it, a range's bounds (the DBC's by default), a
        counter's modulo. False where the signal cannot be watched."""
        _, msg = self.dbc_of.get(frame, (None, None))
        if msg is None:
            self.p.add(f.mark("frame"), f.sub("frame"), "a frame of a bus's DBC file", frame)
            return False
        name = params.get("signal")
        if name is None:
            if otype is not ObserverType.MESSAGE_COUNTER:
                return False  # its absence is reported
            sig = msg.multiplexer
            if sig is None:
                self.p.add(f.m.mark, f.sub("signal"), f"a signal ({msg.name} has no multiplexer to count "
                           "with)", MISSING)
                return False
        else:
            sig = msg.signal(name)
            if sig is None:
                self.p.add(f.mark("signal"), f.sub("signal"),
                           f"a signal of {msg.name} ({known(s.name for s in msg.signals)})", name)
                return False
        if sig.is_float:
            self.p.add(f.mark("signal"), f.sub("signal"), "an integer signal, not a float", sig.name)
            return False
        params["signal"] = sig.name
        params["layout"] = sig.layout()  # plain values: `model show --json` shows them
        if sig.multiplexer_ids is not None and msg.multiplexer is not None:
            params["multiplexer"] = {**msg.multiplexer.layout(), "ids": list(sig.multiplexer_ids)}
        if otype is ObserverType.MESSAGE_COUNTER and sig.is_multiplexer:
            # a multiplexer steps through the values its signals are sent for
            params["sequence"] = sorted({i for s in msg.signals for i in s.multiplexer_ids or ()})
        elif otype is ObserverType.MESSAGE_COUNTER:
            params["modulo"] = 1 << sig.length  # raw values, 0 after the largest
        if otype is ObserverType.SIGNAL_RANGE:
            for key, dbc_value in (("min", sig.minimum), ("max", sig.maximum)):
                if params.get(key) is None:
                    params[key] = dbc_value
                if params[key] is None:
                    self.p.add(f.m.mark, f.sub(key), f"a number ({sig.name} has no {key}imum in the DBC)",
                               MISSING)
                    return False
            if params["min"] > params["max"]:
                self.p.add(f.mark("max"), f.sub("max"), f"a number >= min ({params['min']:g})", params["max"])
                return False
        return True

    def _states(self, f: Fields, params: dict[str, Any]) -> list[NMTState]:
        """An observer's ``states`` (default: operational)."""
        states = []
        for state in params.get("states") or (NMTState.OPERATIONAL.value,):
            try:
                states.append(NMTState(state))
            except ValueError:
                self.p.add(f.mark("states"), f.sub("states"),
                           "NMT states among " + ", ".join(s.value for s in NMTState), state)
        return states

    def _node_guard(self, oid: str, f: Fields, node: str, params: dict[str, Any]) -> Observer | None:
        """Node guarding (CiA 301) of a node without heartbeat: the master
        named by the node's ``guarded_by`` sends a remote frame on 0x700+id
        every guard time, the node answers with its NMT state and a toggle
        bit. The observation needs the master too (``extra``)."""
        p = self.components[node].params
        states = self._states(f, params)
        path = f"nodes.{node}"
        if p["guarded_by"] is None:
            self.p.add(self.component_marks[node], f"{path}.guarded_by",
                       f"the service that guards the node (observer {oid} watches it)", MISSING)
            return None
        if not p["guard_ms"]:
            self.p.add(self.component_marks[node], f"{path}.guard_ms",
                       f"a guard time in ms > 0, from the model or the EDS's 0x100C (observer {oid} "
                       "watches it)", p["guard_ms"] if p["guard_ms"] is not None else MISSING)
            return None
        if p["heartbeat_ms"]:
            self.p.add(self.component_marks[node], f"{path}.heartbeat_ms",
                       f"no heartbeat on a guarded node (CiA 301: one or the other; observer {oid})",
                       p["heartbeat_ms"])
            return None
        guard_ms = p["guard_ms"]
        life_ms = guard_ms * (p["life_factor"] or CYCLE_TOLERANCE)
        answer_ms = params.get("answer_ms") or guard_ms
        if answer_ms > life_ms:
            self.p.add(f.mark("answer_ms"), f.sub("answer_ms"),
                       f"a time up to the node life time ({life_ms:g} ms)", answer_ms)
        params = {**params, "states": tuple(states), "guard_ms": guard_ms, "life_ms": life_ms,
                  "answer_ms": answer_ms}
        return Observer(oid, ObserverType.NODE_GUARD, connection=f"{node}.heartbeat",
                        extra=(p["guarded_by"],), params=MappingProxyType(params))

    def _heartbeat(self, oid: str, f: Fields, node: str, params: dict[str, Any]) -> Observer | None:
        producer_ms = self.components[node].params["heartbeat_ms"]
        states = self._states(f, params)
        if not producer_ms:
            self.p.add(self.component_marks[node], f"nodes.{node}.heartbeat_ms",
                       f"a heartbeat period in ms > 0 (observer {oid} consumes it)", producer_ms)
            return None
        consumer_ms = params.get("consumer_ms")
        if consumer_ms is None:
            consumer_ms = CYCLE_TOLERANCE * producer_ms
        elif consumer_ms <= producer_ms:
            self.p.add(f.mark("consumer_ms"), f.sub("consumer_ms"),
                       f"a consumer time above the producer time ({producer_ms} ms of {node})",
                       consumer_ms)
        params = {**params, "consumer_ms": consumer_ms, "states": tuple(states),
                  "mandatory": bool(params.get("mandatory") or False)}
        return Observer(oid, ObserverType.HEARTBEAT, connection=f"{node}.heartbeat",
                        params=MappingProxyType(params))

    def _expect_connection(self, ref: str, mark: Mark, path: str, types: tuple) -> bool:
        conn = self.connections.get(ref)
        if conn is None and ref in self.dropped_connections:
            return False  # its definition's problem is reported
        what = " or ".join(t.value for t in types)
        if conn is None:
            self.p.add(mark, path, f"one of the known {what} connections ({self._known(types)})", ref)
            return False
        if conn.type not in types:
            self.p.add_text(mark, path, f"a connection of type {what}", f"{conn.type.value} {ref!r}")
            return False
        return True


def _channel(value: Any) -> str | int:
    if isinstance(value, bool) or not isinstance(value, (str, int)) or value == "":
        raise ValueError
    if isinstance(value, int) and not 0 <= value <= MANY:
        raise ValueError
    return TEXT.convert(value) if isinstance(value, str) else value


def _sdo_value(value: Any, size: int) -> bool:
    if isinstance(value, str):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    return (isinstance(value, int) and not isinstance(value, bool)
            and -(1 << (8 * size - 1)) <= value < 1 << (8 * size))


def _scalar_option(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    return isinstance(value, (str, int))  # bool is an int


def choice_int(values: tuple[int, ...]) -> Check:
    def convert(value: Any) -> int:
        if isinstance(value, bool) or value not in values:
            raise ValueError
        return value

    return Check("one of " + ", ".join(map(str, values)), convert)


def _replace_inputs(conn: Connection, inputs: tuple[str, ...]) -> Connection:
    return replace(conn, inputs=inputs)


def _items(mapping: LMap):
    for key in mapping:
        yield key, mapping[key], mapping.key_marks[key], mapping.value_marks[key]


_KIND_WORDS = {Kind.SERVICE: "services", Kind.CANOPEN_NODE: "CANopen nodes", Kind.CAN_NODE: "CAN nodes",
               Kind.BUS: "buses", Kind.BROKER: "brokers"}


def _plural(kinds: tuple[Kind, ...]) -> str:
    return " or ".join(_KIND_WORDS[k] for k in kinds)


def _article(kinds: tuple[Kind, ...]) -> str:
    words = {Kind.SERVICE: "a service", Kind.CANOPEN_NODE: "a CANopen node", Kind.CAN_NODE: "a CAN node",
             Kind.BUS: "a bus", Kind.BROKER: "a broker"}
    return " or ".join(words[k] for k in kinds)
