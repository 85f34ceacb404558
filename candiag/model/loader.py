"""Load a model from YAML (schema: docs/model.md), reporting every problem
at once with its position."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from ..errors import ModelError
from . import canopen_ids
from .fields import (
    ENV, FLAG, MATCH, MISSING, NAMES, TEXT, Check, Fields, Problems, as_map,
    choice, describe, integer, known, list_marks, number,
)
from .frames import check_cob_ids
from .located import MAX_BYTES, LMap, LoadProblem, Mark, decode, load as load_located
from .types import (
    CONNECTION_OBSERVERS, DEFAULT_FAULT_MODES, DEFAULT_PRIORS, Backend, Component,
    Connection, ConnectionType, FaultMode, Kind, Model, NMTState, Observer,
    ObserverType, RateLimit, RepairSettings, SdoWrite,
)

SECTIONS = ("name", "settle_ms", "defaults", "buses", "brokers", "services",
            "nodes", "can_nodes", "connections", "observers")
KIND_SECTION = {
    "buses": Kind.BUS, "brokers": Kind.BROKER, "services": Kind.SERVICE,
    "nodes": Kind.CANOPEN_NODE, "can_nodes": Kind.CAN_NODE,
}
COMMON_KEYS = ("prior", "fault_mode", "repair", "description")
KIND_KEYS = {
    Kind.SERVICE: ("run", "backend", "cwd", "env", "unit", "pid_file", "match", "ready_event",
                   "on_agent_exit", "user"),
    Kind.CANOPEN_NODE: ("node_id", "bus", "eds", "heartbeat_ms", "reset", "sdo", "emulate",
                        "boot_timeout_ms"),
    Kind.CAN_NODE: ("bus",),
    Kind.BUS: ("interface", "channel", "bitrate", "fd", "restart_ms", "options"),
    Kind.BROKER: ("host", "port", "run", "backend", "unit", "cwd", "env"),
}
#: The upper bounds of numbers that have no natural one: a day in ms or s,
#: a million of a count.
DAY_MS, DAY_S, MANY = 86_400_000, 86_400, 1_000_000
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
    ObserverType.PERIODIC_FRAME: ("frame", True, (ConnectionType.FRAME,), {"max_gap_ms": POS_MS},
                                  {"min_gap_ms": POS_MS, "dlc": integer(0, 64, "a DLC")}),
    ObserverType.CONDITIONAL_FRAME: ("frame", True, (ConnectionType.FRAME,),
                                     {"after": TEXT, "within_ms": POS_MS},
                                     {"pair": choice(["none", "node", "sdo"]), "stale_ms": POS_MS}),
    ObserverType.HEARTBEAT: ("node", False, (Kind.CANOPEN_NODE,), {},
                             {"states": NAMES, "consumer_ms": POS_MS, "mandatory": FLAG}),
    ObserverType.EMCY: ("node", False, (Kind.CANOPEN_NODE,), {}, {}),
    ObserverType.BUS_STATE: ("bus", False, (Kind.BUS,), {},
                             {"max_error_rate": number(0.0, what="error frames per second", cap=MANY),
                              "silent_ms": POS_MS}),
    ObserverType.ALIVE: ("service", False, (Kind.SERVICE, Kind.BROKER), {}, {}),
    ObserverType.PROGRESS: ("service", False, (Kind.SERVICE,), {"within_ms": POS_MS}, {}),
    ObserverType.MEMORY: ("service", False, (Kind.SERVICE,), {"max_mb": number(0.0, open_lo=True, what="a size in MB", cap=MANY)}, {}),
}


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
            repair_map = f.mapping("repair")
            repair = (self._repair(repair_map, f.sub("repair"), self.repair_default)
                      if repair_map is not None else self.repair_default)
            params = self._params(kind, f)
            params["description"] = f.get("description", TEXT)
            self.components[cid] = Component(cid, kind, prior, fault_mode, repair,
                                             MappingProxyType(params))
            self.component_marks[cid] = key_mark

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
                    "options": MappingProxyType(self._options(options, f.sub("options")))}
        if kind is Kind.CAN_NODE:
            return {"bus": self._ref_later(f, "bus")}
        # CANopen node
        node_id = f.get("node_id", integer(1, 127, "a node id"), required=True)
        heartbeat_ms = f.get("heartbeat_ms", integer(0, 65535, "a heartbeat period in ms"),
                             default=0)
        eds = f.get("eds", TEXT)
        if eds is not None and not os.path.isfile(self.base_dir / eds):  # False on any OSError
            self.p.add(f.mark("eds"), f.sub("eds"), f"an EDS file (relative to {self.base_dir})", eds)
        return {"node_id": node_id, "bus": self._ref_later(f, "bus"),
                "eds": str(self.base_dir / eds) if eds else None,
                "heartbeat_ms": heartbeat_ms,
                "reset": f.get("reset", choice(["node", "communication"]), default="node"),
                "sdo": tuple(self._sdo_list(f)),
                "emulate": f.get("emulate", FLAG, default=False),
                "boot_timeout_ms": f.get("boot_timeout_ms", POS_MS, default=2000.0)}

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
        types = [t.value for t in ObserverType]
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
            if otype is ObserverType.PERIODIC_FRAME:
                lo, hi = params.get("min_gap_ms"), params.get("max_gap_ms")
                if lo is not None and hi is not None and lo >= hi:
                    self.p.add(f.mark("min_gap_ms"), f.sub("min_gap_ms"),
                               f"a time below max_gap_ms ({hi:g})", lo)
            return Observer(oid, otype, connection=target, extra=extra, params=MappingProxyType(params))
        if not self._expect_kind(target, mark, path, allowed, _article(allowed)):
            return None
        if otype is ObserverType.HEARTBEAT:
            return self._heartbeat(oid, f, target, params)
        return Observer(oid, otype, component=target, params=MappingProxyType(params))

    def _heartbeat(self, oid: str, f: Fields, node: str, params: dict[str, Any]) -> Observer | None:
        producer_ms = self.components[node].params["heartbeat_ms"]
        states_raw = params.get("states") or (NMTState.OPERATIONAL.value,)
        states = []
        for state in states_raw:
            try:
                states.append(NMTState(state))
            except ValueError:
                self.p.add(f.mark("states"), f.sub("states"),
                           "NMT states among " + ", ".join(s.value for s in NMTState), state)
        if not producer_ms:
            self.p.add(self.component_marks[node], f"nodes.{node}.heartbeat_ms",
                       f"a heartbeat period in ms > 0 (observer {oid} consumes it)", producer_ms)
            return None
        consumer_ms = params.get("consumer_ms")
        if consumer_ms is None:
            consumer_ms = 3.0 * producer_ms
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
    from dataclasses import replace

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
