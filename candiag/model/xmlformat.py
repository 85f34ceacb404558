"""The paper's XML model format (Steinbauer et al., section 4, Table 1):
import into candiag's YAML schema, and export back.

The paper describes each service as a ``<component id="...">`` holding
``<rule class="...">`` elements with ``<property name="...">value</property>``
children. The rules map onto our model like this (C is the component that
holds the rule):

=================================  ==========================================
rule class and properties           in the YAML model
=================================  ==========================================
SPAWNS-PROCESS-RULE                 observer ``threads`` on C, ``min: N``
  min-process-count N
DIRECT-DEPENDENCY-RULE              a strong ``call`` connection ``X_C`` from X
  component-id X                    to C (C strongly depends on X)
PERIODIC-EVENT-PRODUCTION-RULE      ``event`` connection E produced by C and
  event-name E, max-sleep-time ms   observer ``periodic_event``, ``max_gap_ms``
CONDITIONAL-EVENT-PRODUCTION-RULE   event E produced by C, observer
  event-name E, trigger-event-name  ``conditional_event`` (``after: T``,
  T, max-delay-time ms              ``within_ms``); C consumes T
PERIODIC-METHOD-CALL-RULE           ``call`` connection m from X to C and
  method-name m, component-id X     observer ``periodic_call`` (``client: C``,
  (the server), max-sleep-time ms,  ``max_gap_ms``, ``answer_within_ms``)
  [max-response-time ms]
EVENT-DEPENDENCY-RULE               C is a consumer of E (a weak dependency)
  event-name E
EVENT-PRODUCTION-RULE (ours)        event E produced by C, with no observer
  event-name E
=================================  ==========================================

The last class is not in the paper: the export writes it for an event that
no observer watches, so that the consumers of that event still have it.
The root is either a bare ``<component>`` or any element wrapping several
(``<model name="...">``). Components named only as a server become
services. Every imported service is observe-only (backend ``observe``): the
format gives no command, so candiag diagnoses but never restarts them.

Positions: the tree is ElementTree's, built by its ``TreeBuilder`` from
expat (the parser ElementTree itself uses) so that each element keeps the
line and column of its start tag for the ``FILE:LINE:COL`` of a problem.
Entity declarations are refused (no entity expansion).
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, Callable
from xml.parsers import expat

from ..errors import ModelError
from .fields import MISSING, Check, Problems, known
from .located import Mark
from .types import Connection, ConnectionType, Kind, Model, Observer, ObserverType

SPAWNS = "SPAWNS-PROCESS-RULE"
DIRECT = "DIRECT-DEPENDENCY-RULE"
PERIODIC_EVENT = "PERIODIC-EVENT-PRODUCTION-RULE"
CONDITIONAL_EVENT = "CONDITIONAL-EVENT-PRODUCTION-RULE"
PERIODIC_CALL = "PERIODIC-METHOD-CALL-RULE"
EVENT_DEPENDENCY = "EVENT-DEPENDENCY-RULE"
EVENT_PRODUCTION = "EVENT-PRODUCTION-RULE"


def _count(text: str) -> int:
    if not re.fullmatch(r"\+?[0-9]+", text) or int(text) < 1:
        raise ValueError
    return int(text)


def _ms(text: str) -> int | float:
    value = float(text)  # ValueError on anything else
    if not math.isfinite(value) or value <= 0:
        raise ValueError
    return int(value) if value.is_integer() else value


def _name(text: str) -> str:
    if not text:
        raise ValueError
    return text


COUNT = Check("an integer >= 1", _count)
MS = Check("a time in ms > 0", _ms)
NAME = Check("a non-empty name", _name)

#: Rule class -> (required properties, optional properties).
RULES: dict[str, tuple[dict[str, Check], dict[str, Check]]] = {
    SPAWNS: ({"min-process-count": COUNT}, {}),
    DIRECT: ({"component-id": NAME}, {}),
    PERIODIC_EVENT: ({"event-name": NAME, "max-sleep-time": MS}, {}),
    CONDITIONAL_EVENT: ({"event-name": NAME, "trigger-event-name": NAME, "max-delay-time": MS}, {}),
    PERIODIC_CALL: ({"method-name": NAME, "component-id": NAME, "max-sleep-time": MS},
                    {"max-response-time": MS}),
    EVENT_DEPENDENCY: ({"event-name": NAME}, {}),
    EVENT_PRODUCTION: ({"event-name": NAME}, {}),
}
_PRODUCTION_RULES = (PERIODIC_EVENT, CONDITIONAL_EVENT, EVENT_PRODUCTION)
_A = {"event": "an event", "call": "a call"}


# -- parsing with positions ---------------------------------------------------
class _Refused(Exception):
    def __init__(self, mark: Mark, what: str) -> None:
        super().__init__(what)
        self.mark, self.what = mark, what


def _parse(xml_text: str, source: str) -> tuple[ET.Element, dict[ET.Element, Mark]]:
    builder = ET.TreeBuilder()
    parser = expat.ParserCreate()
    parser.buffer_text = True
    marks: dict[ET.Element, Mark] = {}

    def here() -> Mark:
        return Mark(parser.CurrentLineNumber, parser.CurrentColumnNumber + 1)

    def start(tag: str, attrs: dict[str, str]) -> None:
        marks[builder.start(tag, attrs)] = here()

    def entity(name: str, *_: Any) -> None:
        raise _Refused(here(), f"<!ENTITY {name}>")

    parser.StartElementHandler = start
    parser.EndElementHandler = builder.end
    parser.CharacterDataHandler = builder.data
    parser.EntityDeclHandler = entity
    try:
        parser.Parse(xml_text, True)
    except expat.ExpatError as exc:
        raise ModelError([f"{source}:{exc.lineno}:{exc.offset + 1}: document: "
                          f"expected well-formed XML, got {expat.ErrorString(exc.code)}"]) from None
    except _Refused as exc:
        raise ModelError([f"{source}:{exc.mark.line}:{exc.mark.col}: document: "
                          f"expected XML without entity declarations, got {exc.what}"]) from None
    return builder.close(), marks


@dataclass
class _Rule:
    component: str
    cls: str
    props: dict[str, Any]
    marks: dict[str, Mark]  # per property, and "" for the rule element
    paths: dict[str, str]

    def at(self, prop: str = "") -> tuple[Mark, str]:
        return self.marks.get(prop, self.marks[""]), self.paths.get(prop, self.paths[""])


def _read(root: ET.Element, marks: dict[ET.Element, Mark], p: Problems,
          source: str) -> tuple[str, list[str], list[_Rule]]:
    """The model name, the defined component ids and every valid rule."""
    if root.tag == "component":
        name, elements, base = PurePath(source).stem, [root], ""
    else:
        name, elements, base = root.get("name") or PurePath(source).stem, [], root.tag + "."
        for child in root:
            if child.tag == "component":
                elements.append(child)
            else:
                p.add(marks[child], f"{root.tag}.{child.tag}", "a <component> element", child.tag)
    defined: dict[str, Mark] = {}
    rules: list[_Rule] = []
    for n, element in enumerate(elements, 1):
        cid = (element.get("id") or "").strip()
        if not cid:
            p.add(marks[element], f"{base}component[{n}].id", "a component id", MISSING)
            continue
        if cid in defined:
            p.add_text(marks[element], f"{base}component[{cid}].id", "a component id used once",
                       f"{cid!r}, already defined at line {defined[cid].line}")
            continue
        defined[cid] = marks[element]
        for i, child in enumerate(element, 1):
            path = f"{base}component[{cid}].rule[{i}]"
            if child.tag != "rule":
                p.add(marks[child], path, "a <rule> element", child.tag)
                continue
            rule = _rule(child, cid, path, marks, p)
            if rule is not None:
                rules.append(rule)
    return name, list(defined), rules


def _rule(element: ET.Element, cid: str, path: str, marks: dict[ET.Element, Mark],
          p: Problems) -> _Rule | None:
    cls = element.get("class")
    if cls not in RULES:
        p.add(marks[element], f"{path}.class", "one of " + ", ".join(RULES),
              MISSING if cls is None else cls)
        return None
    required, optional = RULES[cls]
    allowed = {**required, **optional}
    rule = _Rule(cid, cls, {}, {"": marks[element]}, {"": path})
    ok = True
    for child in element:
        pname = child.get("name")
        ppath = f"{path}.property[{pname}]" if pname else f"{path}.property"
        if child.tag != "property":
            p.add(marks[child], f"{path}.{child.tag}", "a <property> element", child.tag)
            ok = False
            continue
        if pname not in allowed:
            p.add(marks[child], ppath, f"a <property> of {cls} named one of " + ", ".join(allowed),
                  MISSING if pname is None else pname)
            ok = False
            continue
        if pname in rule.marks:
            p.add_text(marks[child], ppath, "each property once",
                       f"{pname!r} again (first at line {rule.marks[pname].line})")
            ok = False
            continue
        rule.marks[pname], rule.paths[pname] = marks[child], ppath
        text = (child.text or "").strip()
        try:
            rule.props[pname] = allowed[pname].convert(text)
        except ValueError:
            p.add(marks[child], ppath, allowed[pname].expected, text)
            ok = False
    for pname, check in required.items():
        if pname not in rule.marks:
            p.add(marks[element], f"{path}.property[{pname}]", check.expected, MISSING)
            ok = False
    return rule if ok else None


# -- building the YAML model --------------------------------------------------
@dataclass
class _Draft:
    name: str
    services: dict[str, str | None] = field(default_factory=dict)  # id -> comment
    connections: dict[str, dict[str, Any]] = field(default_factory=dict)
    connection_rules: dict[str, _Rule] = field(default_factory=dict)
    observers: dict[str, dict[str, Any]] = field(default_factory=dict)
    calls: list[tuple[str, str, _Rule]] = field(default_factory=list)  # client, server


class _Importer:
    def __init__(self, source: str) -> None:
        self.p = Problems(source)
        self.events: dict[str, _Rule] = {}  # event name -> its first production rule

    def run(self, xml_text: str, source: str) -> _Draft:
        root, marks = _parse(xml_text, source)
        name, defined, rules = _read(root, marks, self.p, source)
        if self.p:  # the references below would only repeat these problems
            raise ModelError(self.p.lines())
        d = self.d = _Draft(name, {cid: None for cid in defined})
        for r in rules:  # an event's name is its own, whatever rule comes first
            if r.cls in _PRODUCTION_RULES:
                self.events.setdefault(r.props["event-name"], r)
        taken = set(self.events) | {r.props["method-name"] for r in rules if r.cls == PERIODIC_CALL}
        for r in rules:
            c = r.component
            if r.cls == SPAWNS:
                self._observer(f"{c}_threads", {"type": "threads", "service": c,
                                                "min": r.props["min-process-count"]})
            elif r.cls == DIRECT:
                self._direct(r, taken)
            elif r.cls in _PRODUCTION_RULES:
                self._produce(r)
            elif r.cls == PERIODIC_CALL:
                self._method(r)
        for r in rules:  # every produced event is known now
            if r.cls == EVENT_DEPENDENCY:
                self._consume(r, "event-name", own_is_error=True)
            elif r.cls == CONDITIONAL_EVENT:
                self._consume(r, "trigger-event-name", own_is_error=False)
        self._check_cycles()
        if self.p:
            raise ModelError(self.p.lines())
        return d

    def _service(self, r: _Rule, prop: str) -> str | None:
        server = r.props[prop]
        if server == r.component:
            mark, path = r.at(prop)
            self.p.add(mark, path, f"a component other than {r.component} itself", server)
            return None
        self.d.services.setdefault(server, "referenced, not defined in the XML")
        return server

    def _direct(self, r: _Rule, taken: set[str]) -> None:
        server = self._service(r, "component-id")
        if server is None:
            return
        for conn in self.d.connections.values():
            if conn.get("dependency") and conn["from"] == server and conn["to"] == [r.component]:
                return  # the same dependency again
        cid = _unique(f"{server}_{r.component}", lambda n: n in taken or n in self.d.connections)
        self.d.connections[cid] = {"type": "call", "from": server, "to": [r.component],
                                   "dependency": True}
        self.d.connection_rules[cid] = r
        self.d.calls.append((r.component, server, r))

    def _claim(self, r: _Rule, prop: str, ctype: str, producer: str) -> dict[str, Any] | None:
        """The connection named by ``prop``: created, or checked to match."""
        cid = r.props[prop]
        mark, path = r.at(prop)
        event = self.events.get(cid)
        if ctype == "call" and event is not None:
            self.p.add_text(mark, path, f"a name not used by an event ({event.cls} at line "
                            f"{event.marks[''].line})", repr(cid))
            return None
        conn = self.d.connections.get(cid)
        if conn is None:
            conn = self.d.connections[cid] = {"type": ctype, "from": producer, "to": []}
            self.d.connection_rules[cid] = r
        elif conn["from"] != producer:
            what = "produced" if ctype == "event" else "served"
            line = self.d.connection_rules[cid].marks[""].line
            self.p.add_text(mark, path, f"{_A[ctype]} {what} by one component ({cid} is {what} "
                            f"by {conn['from']}, line {line})", repr(producer))
            return None
        return conn

    def _produce(self, r: _Rule) -> None:
        c, event = r.component, r.props["event-name"]
        if self._claim(r, "event-name", "event", c) is None:
            return
        if r.cls == PERIODIC_EVENT:
            self._observer(f"{event}_periodic", {"type": "periodic_event", "event": event,
                                                 "max_gap_ms": r.props["max-sleep-time"]})
        elif r.cls == CONDITIONAL_EVENT:
            trigger = r.props["trigger-event-name"]
            self._observer(f"{event}_after_{trigger}", {
                "type": "conditional_event", "event": event, "after": trigger,
                "within_ms": r.props["max-delay-time"]})

    def _method(self, r: _Rule) -> None:
        server = self._service(r, "component-id")
        if server is None:
            return
        conn = self._claim(r, "method-name", "call", server)
        if conn is None:
            return
        if r.component not in conn["to"]:
            conn["to"].append(r.component)
        method = r.props["method-name"]
        body = {"type": "periodic_call", "call": method, "client": r.component,
                "max_gap_ms": r.props["max-sleep-time"]}
        if "max-response-time" in r.props:
            body["answer_within_ms"] = r.props["max-response-time"]
        self._observer(f"{method}_{r.component}_calls", body)
        self.d.calls.append((r.component, server, r))

    def _consume(self, r: _Rule, prop: str, own_is_error: bool) -> None:
        event = r.props[prop]
        conn = self.d.connections.get(event)
        mark, path = r.at(prop)
        if conn is None or conn["type"] != "event":
            events = [k for k, v in self.d.connections.items() if v["type"] == "event"]
            self.p.add(mark, path, f"an event that a component produces ({known(events)})", event)
        elif conn["from"] == r.component:
            if own_is_error:
                self.p.add_text(mark, path, "an event of another component",
                                f"{event!r}, produced by {r.component} itself")
        elif r.component not in conn["to"]:
            conn["to"].append(r.component)

    def _observer(self, oid: str, body: dict[str, Any]) -> None:
        self.d.observers[_unique(oid, self.d.observers.__contains__)] = body

    def _check_cycles(self) -> None:
        deps: dict[str, list[str]] = {}
        for client, server, *_ in self.d.calls:
            deps.setdefault(client, []).append(server)
        for client, server, rule in self.d.calls:
            path = _find_path(deps, server, client)
            if path is not None:
                mark, where = rule.at("component-id")
                self.p.add_text(mark, where, "no cycle of strong dependencies",
                                " -> ".join([client, *path]))
                return  # one report per cycle is enough; the first will do


def _find_path(deps: dict[str, list[str]], start: str, goal: str) -> list[str] | None:
    stack, seen = [(start, [start])], {start}
    while stack:
        node, path = stack.pop()
        if node == goal:
            return path
        for nxt in deps.get(node, ()):
            if nxt not in seen:
                seen.add(nxt)
                stack.append((nxt, [*path, nxt]))
    return None


def _unique(base: str, taken: Callable[[str], bool]) -> str:
    name, n = base, 2
    while taken(name):
        name, n = f"{base}_{n}", n + 1
    return name


# -- YAML text ------------------------------------------------------------------
_PLAIN = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*")
_RESERVED = {"y", "n", "yes", "no", "true", "false", "on", "off", "null"}


def _scalar(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        raise TypeError(value)
    if isinstance(value, int):
        return repr(value)
    if isinstance(value, float):  # YAML 1.1 wants a dot in a float: 1.0e-05, not 1e-05
        return re.sub(r"^([-+]?[0-9]+)(?=e)", r"\1.0", repr(value))
    if isinstance(value, list):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    text = str(value)
    if _PLAIN.fullmatch(text) and text.lower() not in _RESERVED:
        return text
    return json.dumps(text, ensure_ascii=False)  # a JSON string is a YAML double-quoted one


def _flow(body: dict[str, Any]) -> str:
    return "{" + ", ".join(f"{k}: {_scalar(v)}" for k, v in body.items()
                           if k != "dependency" and v != []) + "}"


def _section(title: str, rows: dict[str, tuple[str, str | None]]) -> list[str]:
    if not rows:
        return []
    keys = {cid: _scalar(cid) + ":" for cid in rows}
    width = max(len(k) for k in keys.values())
    lines = ["", f"{title}:"]
    for cid, (text, comment) in rows.items():
        line = f"  {keys[cid]:<{width}} {text}"
        lines.append(f"{line}   # {comment}" if comment else line)
    return lines


def xml_to_yaml_text(xml_text: str, source: str = "<xml>") -> str:
    """Translate a model in the paper's XML format into a YAML document of
    our schema (for :func:`candiag.model.parse_model`). Raises
    :class:`ModelError` with every problem as ``FILE:LINE:COL: path:
    expected WHAT, got VALUE``."""
    d = _Importer(source).run(xml_text, source)
    origin = " ".join(source.split())
    lines = [
        f"# Imported by candiag from {origin}, a model in the XML format of",
        "# Steinbauer et al. (section 4, Table 1). Every service is observe-only, as",
        "# the XML gives no command: add `run: [argv...]` to let candiag restart it.",
        f"name: {_scalar(d.name)}",
    ]
    lines += _section("services", {cid: ("{backend: observe}", note)
                                   for cid, note in d.services.items()})
    lines += _section("connections", {
        cid: (_flow(body), "strong dependency" if body.get("dependency") else None)
        for cid, body in d.connections.items()})
    lines += _section("observers", {oid: (_flow(body), None) for oid, body in d.observers.items()})
    return "\n".join(lines) + "\n"


# -- export -----------------------------------------------------------------------
def _number(value: Any) -> str:
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return repr(value) if isinstance(value, float) else str(value)


def _add_rule(parent: ET.Element, cls: str, props: list[tuple[str, Any]]) -> None:
    rule = ET.SubElement(parent, "rule", {"class": cls})
    for pname, value in props:
        prop = ET.SubElement(rule, "property", {"name": pname})
        prop.text = _number(value) if isinstance(value, (int, float)) else str(value)


def model_to_xml(model: Model) -> str:
    """Export the parts of ``model`` the paper's format can say: services,
    their thread counts, strong dependencies, periodic and conditional
    events, periodic calls and event dependencies. A comment lists what was
    left out (buses, nodes, frames, process observers, ...)."""
    services = [c.id for c in model.components.values() if c.kind is Kind.SERVICE]
    is_service = set(services).__contains__
    watched: dict[str, list[Observer]] = {}
    for obs in model.observers.values():
        watched.setdefault(obs.connection or "", []).append(obs)
    events = {cid for cid, c in model.connections.items()
              if c.type is ConnectionType.EVENT and is_service(c.producer)}
    used_connections: set[str] = set()
    used_observers: set[str] = set()
    root = ET.Element("model", {"name": model.name})
    for sid in services:
        element = ET.SubElement(root, "component", {"id": sid})
        for obs in model.observers.values():
            if obs.type is ObserverType.THREADS and obs.component == sid:
                _add_rule(element, SPAWNS, [("min-process-count", obs.params["min"])])
                used_observers.add(obs.id)
        for conn in model.connections.values():
            if sid in conn.consumers and is_service(conn.producer) \
                    and conn.type is not ConnectionType.FRAME:
                _export_consumed(element, sid, conn, watched, used_connections, used_observers)
        for conn in model.connections.values():
            if conn.id in events and conn.producer == sid:
                _export_event(element, conn, watched, events, used_observers)
                used_connections.add(conn.id)
    left_out = _left_out(model, services, used_connections, used_observers)
    ET.indent(root)
    body = ET.tostring(root, encoding="unicode")
    note = f" exported by candiag from {model.source}"
    if left_out:
        note += f"; left out, as the format cannot say them: {left_out}"
    note = re.sub(r"-(?=-)", "- ", note)  # "--" may not appear in an XML comment
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<!--{note} -->\n{body}\n'


def _export_consumed(element: ET.Element, sid: str, conn: Connection,
                     watched: dict[str, list[Observer]], used_connections: set[str],
                     used_observers: set[str]) -> None:
    calls = [o for o in watched.get(conn.id, ()) if conn.type is ConnectionType.CALL
             and o.type is ObserverType.PERIODIC_CALL and o.params.get("client") == sid]
    for obs in calls:
        props = [("method-name", conn.id), ("component-id", conn.producer),
                 ("max-sleep-time", obs.params["max_gap_ms"])]
        if obs.params.get("answer_within_ms") is not None:
            props.append(("max-response-time", obs.params["answer_within_ms"]))
        _add_rule(element, PERIODIC_CALL, props)
        used_observers.add(obs.id)
    if conn.strong and not calls:
        _add_rule(element, DIRECT, [("component-id", conn.producer)])
    if conn.type is ConnectionType.EVENT:
        _add_rule(element, EVENT_DEPENDENCY, [("event-name", conn.id)])
    if calls or conn.strong or conn.type is ConnectionType.EVENT:
        used_connections.add(conn.id)


def _export_event(element: ET.Element, conn: Connection, watched: dict[str, list[Observer]],
                  events: set[str], used_observers: set[str]) -> None:
    written = False
    for obs in watched.get(conn.id, ()):
        if obs.type is ObserverType.PERIODIC_EVENT:
            _add_rule(element, PERIODIC_EVENT, [("max-sleep-time", obs.params["max_gap_ms"]),
                                                ("event-name", conn.id)])
        elif obs.type is ObserverType.CONDITIONAL_EVENT and obs.params["after"] in events:
            _add_rule(element, CONDITIONAL_EVENT, [
                ("event-name", conn.id), ("trigger-event-name", obs.params["after"]),
                ("max-delay-time", obs.params["within_ms"])])
        else:
            continue
        used_observers.add(obs.id)
        written = True
    if not written:
        _add_rule(element, EVENT_PRODUCTION, [("event-name", conn.id)])


def _left_out(model: Model, services: list[str], used_connections: set[str],
              used_observers: set[str]) -> str:
    kinds = Counter(c.kind for c in model.components.values()
                    if c.kind is not Kind.SERVICE and not c.implicit)
    conns = Counter(c.type.value for c in model.connections.values() if c.id not in used_connections)
    obs = Counter(o.type.value for o in model.observers.values()
                  if o.id not in used_observers and not o.params.get("implicit"))
    parts = [_KIND_WORDS[kind][n != 1].format(n) for kind, n in sorted(kinds.items())]
    parts += [f"{n} {ctype} connection{'s' * (n != 1)}" for ctype, n in sorted(conns.items())]
    parts += [f"{n} {otype} observer{'s' * (n != 1)}" for otype, n in sorted(obs.items())]
    return ", ".join(parts)


_KIND_WORDS = {
    Kind.BUS: ("{} bus", "{} buses"), Kind.BROKER: ("{} broker", "{} brokers"),
    Kind.CANOPEN_NODE: ("{} CANopen node", "{} CANopen nodes"),
    Kind.CAN_NODE: ("{} CAN node", "{} CAN nodes"),
}
