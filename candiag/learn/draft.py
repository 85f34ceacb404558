"""The draft model: what was learned, as YAML with comments.

Pure: learned statistics and names in, the model's text and the list of
what a person has to fill in out. Every learned bound has a comment line
above it with the statistics it came from; what cannot be learned is a
comment starting with ``FILL IN:``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass

from ..model import canopen_ids
from ..model.types import NMTState
from . import rules
from .bus import SYNC_KEY, BusLearner, Follow, IdStats
from .records import LearnedBroker, LearnedService, Names

FILL_IN = "FILL IN:"
MASTER = "master"
UNKNOWN = "unknown"


@dataclass
class Draft:
    text: str
    todo: list[str]  # one line each: what to fill in
    notes: list[str]  # what was learned and what was left out


def safe_name(text: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", text.strip()).strip("_.-")
    return name or "x"


def _q(text: str) -> str:
    """A YAML scalar that stays the string it is (JSON's quoting is YAML's)."""
    return json.dumps(text, ensure_ascii=False)


_PLAIN = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\Z")
#: plain words YAML 1.1 reads as something else than a string
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null"}
#: keys whose values are ids (of components, connections)
_NAME_KEYS = {"from", "to", "frame", "after", "node", "service", "bus", "event", "call", "client"}


def _name(text: str) -> str:
    """An id as YAML reads it back as that string: plain where it can be."""
    return text if _PLAIN.match(text) and text.lower() not in _YAML_WORDS else _q(text)


def _flow(items: dict[str, object]) -> str:
    parts = []
    for key, value in items.items():
        if value is None:
            continue
        if isinstance(value, bool):
            value = "true" if value else "false"
        elif isinstance(value, list):
            value = "[" + ", ".join(_name(v) if key in _NAME_KEYS else str(v) for v in value) + "]"
        elif key in _NAME_KEYS and isinstance(value, str):
            value = _name(value)
        parts.append(f"{key}: {value}")
    return "{" + ", ".join(parts) + "}"


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.todo: list[str] = []

    def section(self, name: str) -> None:
        self.lines += ["", f"{name}:"]

    def comment(self, text: str) -> None:
        self.lines.append(f"  # {text}")

    def fill_in(self, text: str, what: str | None = None) -> None:
        self.lines.append(f"  # {FILL_IN} {text}")
        self.todo.append(what or text)

    def entry(self, key: str, items: dict[str, object]) -> None:
        self.lines.append(f"  {_name(key)}: {_flow(items)}")


@dataclass
class _Frame:
    conn: str
    stats: IdStats
    producer: str
    cob: str  # as the model writes it: 0x080, tpdo1, node2.rpdo1
    to: list[str]
    bus: str | None = None  # written where the producer is no node of the bus
    after: str | None = None  # the connection it follows (SYNC or another frame)
    follow: Follow | None = None


def _hex(cob: int, extended: bool) -> str:
    return f"0x{cob:08X}" if extended else f"0x{cob:03X}"


class _Bus:
    """Assigns each id of a learned bus to its producer and connection."""

    def __init__(self, learner: BusLearner, bus: str, names: Names) -> None:
        self.learner, self.bus, self.names = learner, bus, names
        self.node_names: dict[int, str] = {}
        used: set[str] = set()
        heard = {n for n in learner.nodes if (0x700 + n, False) in learner.ids}
        # an EMCY id is a node's only on a bus where CANopen nodes are heard
        for node_id in sorted(learner.nodes if heard else ()):
            name = safe_name(names.nodes[node_id]) if node_id in names.nodes else f"node{node_id}"
            if name in used:
                name = f"{name}_{node_id}"
            used.add(name)
            self.node_names[node_id] = name
        self.frames: list[_Frame] = []
        self.can_nodes: dict[str, list[str]] = {}  # can node -> its connections
        self.master_needed = False
        sync_to = []
        conn_ids: set[str] = set()
        for (cob, ext), stats in sorted(learner.ids.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            frame = self._assign(cob, ext, stats)
            if frame is None:
                continue
            if frame.conn in conn_ids:
                frame.conn = f"{frame.conn}_{_hex(cob, ext)}"
            conn_ids.add(frame.conn)
            self.frames.append(frame)
        conn_of = {(f.stats.cob_id, f.stats.extended): f.conn for f in self.frames}
        conn_of.update({(0x700 + n, False): f"{node}.heartbeat" for n, node in self.node_names.items()})
        for frame in self.frames:
            frame.after, frame.follow = self._trigger(frame, conn_of)
            if frame.after == "SYNC" and frame.producer in self.node_names.values() \
                    and frame.producer not in sync_to:
                sync_to.append(frame.producer)
        for frame in self.frames:
            if frame.conn == "SYNC":
                frame.to = sync_to

    def _trigger(self, frame: _Frame, conn_of: dict) -> tuple[str | None, Follow | None]:
        """The connection the frame follows by the rules: SYNC first, else
        the other frame tried as its trigger."""
        ids = self.learner.ids
        for key, follow in frame.stats.follows.items():
            sync = key == SYNC_KEY
            if key in conn_of and rules.follows(frame.stats, ids[key], follow, whole=not sync) \
                    and (sync or SYNC_KEY not in frame.stats.follows
                         or not rules.follows(frame.stats, ids[SYNC_KEY],
                                              frame.stats.follows[SYNC_KEY], whole=False)):
                return conn_of[key], follow
        return None, None

    def _assign(self, cob: int, ext: bool, stats: IdStats) -> _Frame | None:
        nodes = self.node_names
        if not ext and HB(cob) in nodes:
            return None  # the node's implicit NODE.heartbeat
        if not ext and canopen_ids.TRANSMIT["emcy"] < cob <= canopen_ids.TRANSMIT["emcy"] + 127 \
                and cob - 0x080 in nodes:
            return None  # watched by the node's emcy observer
        message = self.names.messages.get((cob, ext))
        if not ext and cob in (canopen_ids.NMT, canopen_ids.SYNC) and message is None:
            self.master_needed = True
            conn = "NMT" if cob == canopen_ids.NMT else "SYNC"
            to = list(nodes.values()) if cob == canopen_ids.NMT else []
            return _Frame(conn, stats, MASTER, _hex(cob, ext), to, self.bus)
        pdo = self.names.pdos.get(cob) if not ext else None
        split = pdo[::-1] if pdo is not None and pdo[0] in nodes else \
            (canopen_ids.split(cob) if not ext and message is None else None)
        if split is not None and split[1] in nodes:
            obj, node = split[0], nodes[split[1]]
            if obj in canopen_ids.TRANSMIT:
                return _Frame(f"{node}.{obj}", stats, node,
                              obj if canopen_ids.cob_id(obj, split[1]) == cob else _hex(cob, ext), [])
            self.master_needed = True
            cob_text = f"{node}.{obj}" if canopen_ids.cob_id(obj, split[1]) == cob else _hex(cob, ext)
            return _Frame(f"{node}.{obj}", stats, MASTER, cob_text, [node], self.bus)
        if message is not None:
            conn, sender = safe_name(message[0]), message[1]
            producer = safe_name(sender) if sender else UNKNOWN
        else:
            conn, producer = f"frame_{_hex(cob, ext)}", UNKNOWN
        if producer in nodes.values() or producer == MASTER:
            producer = f"{producer}_device"
        self.can_nodes.setdefault(producer, []).append(conn)
        return _Frame(conn, stats, producer, _hex(cob, ext), [], self.bus)


def HB(cob: int) -> int:  # noqa: N802 - the node id of a heartbeat COB-ID, or -1
    return cob - 0x700 if 0x701 <= cob <= 0x77F else -1


def draft(learner: BusLearner | None, *, bus: str = "can0", interface: str | None = None,
          channel: str | None = None, bitrate: int | None = None, names: Names | None = None,
          services: list[LearnedService] | None = None, broker: LearnedBroker | None = None,
          source: str = "", name: str = "learned") -> Draft:
    """The draft model of what was learned (see the module's docstring)."""
    names = names or Names()
    w = _Writer()
    notes: list[str] = []
    w.lines += [f"# A draft model learned by `candiag model learn` from {source}.",
                "# Every bound has the statistics it was learned from above it (gaps in ms);",
                f"# the lines marked {FILL_IN} need what a bus, a broker and processes cannot tell.",
                "# The rules: docs/learn.md.",
                f"name: {safe_name(name)}"]
    b = _Bus(learner, bus, names) if learner is not None and learner.frames else None
    if learner is not None:
        w.section("buses")
        w.comment(f"{learner.frames} frames over {learner.duration:.3f} s "
                  f"({len(learner.ids)} ids, {learner.error_frames} error frames, "
                  f"{learner.remote_frames} remote frames)")
        if interface is None:
            w.fill_in(f"the interface and channel of {bus} on the robot (learned from a log)",
                      f"buses.{bus}: the interface and channel (socketcan, can0, ...)")
        if bitrate is None:
            w.fill_in("the bitrate: not measured (500000 is the default)",
                      f"buses.{bus}.bitrate: not measured")
        w.entry(bus, {"interface": interface or "socketcan", "channel": _q(channel or "can0"),
                      "bitrate": bitrate})
    if broker is not None:
        w.section("brokers")
        w.comment(f"listened {broker.duration_s:.1f} s: {len(broker.events)} event topics, "
                  f"{len(broker.calls)} calls")
        w.entry("mqtt", {"host": _q(broker.host), "port": broker.port})
    _services(w, b, services or [], broker)
    if b is not None:
        _nodes(w, b, names)
    topics = _topic_ids(broker, {f.conn for f in b.frames} if b is not None else set())
    _connections(w, b, broker, topics)
    _observers(w, b, services or [], broker, topics, notes)
    if w.lines[-1] == "observers:":
        w.lines[-1] = "observers: {}"
    if learner is not None and not learner.frames:
        notes.append(f"no frame on bus {bus}: nothing learned from it")
    if learner is not None:
        if learner.untracked:
            notes.append(f"{learner.untracked} frames of ids past the first {len(learner.ids)} "
                         "were counted, not learned")
        if learner.out_of_order:
            notes.append(f"{learner.out_of_order} frames were out of time order in the recording")
        notes.extend(learner.read_notes)
    return Draft("\n".join(w.lines) + "\n", w.todo, notes)


def _services(w: _Writer, b: _Bus | None, services: list[LearnedService],
              broker: LearnedBroker | None) -> None:
    if not services and (b is None or not b.master_needed) and broker is None:
        return
    w.section("services")
    named = {safe_name(s.name) for s in services}  # a service named master is the master
    if b is not None and b.master_needed and MASTER not in named:
        w.fill_in(f"{MASTER} is the CANopen master that sends SYNC, NMT and the RPDOs: name "
                  "the service that does (and how candiag runs it: run or unit)",
                  f"services.{MASTER}: the service that sends SYNC, NMT and the RPDOs")
        w.entry(MASTER, {})
    for s in services:
        items: dict[str, object] = {}
        if s.backend == "systemd":
            items["unit"] = _q(s.unit or s.name)
        elif s.argv:
            items["run"] = "[" + ", ".join(_q(a) for a in s.argv) + "]"
            if s.cwd:
                items["cwd"] = _q(s.cwd)
        if s.pattern is not None:
            items["match"] = _q(s.pattern)
        if s.pid is None:
            w.fill_in(f"no process of {s.name} was found while learning: check how it is found "
                      "and run", f"services.{s.name}: not running while learning")
        else:
            w.comment(f"pid {s.pid}, sampled {s.samples} times, alive in {s.alive_samples}")
        w.entry(safe_name(s.name), items)
    if broker is not None:
        for producer in _broker_producers(broker):
            if producer in named:
                continue
            w.fill_in(f"{producer} stands for the services that {_ROLES[producer]}: name them",
                      f"services.{producer}: the services that {_ROLES[producer]}")
            w.entry(producer, {})


_ROLES = {"publisher": "publish the events", "server": "answer the calls",
          "client": "make the calls"}


def _broker_producers(broker: LearnedBroker) -> list[str]:
    return [p for p, present in (("publisher", broker.events), ("server", broker.calls),
                                 ("client", broker.calls)) if present]


def _nodes(w: _Writer, b: _Bus, names: Names) -> None:
    learner = b.learner
    if b.node_names:
        w.section("nodes")
        for node_id, node in b.node_names.items():
            stats = learner.nodes[node_id]
            hb = learner.ids.get((0x700 + node_id, False))
            items: dict[str, object] = {"node_id": node_id, "bus": b.bus}
            if node_id in names.eds:
                items["eds"] = _q(names.eds[node_id])
            if hb is not None and hb.gaps.count:
                items["heartbeat_ms"] = rules.heartbeat_ms(hb.gaps)
                states = ", ".join(f"{s.value} {n}" for s, n in stats.states.items())
                w.comment(f"heartbeats: {hb.gaps.summary_ms()}; states heard: {states}; "
                          f"boot-ups: {stats.bootups}; heartbeat_ms = p50, to 10 ms where within 3 %")
            else:
                w.comment(f"no heartbeat heard (EMCY {stats.emcy}): a node by its EMCY id")
            w.entry(node, items)
    if b.can_nodes:
        w.section("can_nodes")
        for node, conns in b.can_nodes.items():
            if node == UNKNOWN:
                w.fill_in(f"{UNKNOWN} stands for the devices that send {len(conns)} plain "
                          f"frame id{'s' if len(conns) != 1 else ''} ({', '.join(conns[:8])}"
                          f"{', ...' if len(conns) > 8 else ''}): name each device and give "
                          "it its frames", f"can_nodes.{UNKNOWN}: the devices behind the plain frames")
            w.entry(node, {"bus": b.bus})


def _connections(w: _Writer, b: _Bus | None, broker: LearnedBroker | None,
                 topics: dict[str, str]) -> None:
    if (b is None or not b.frames) and (broker is None or not (broker.events or broker.calls)):
        return
    w.section("connections")
    w.fill_in("the consumers (to:) of each connection and the strong dependencies between "
              "services (calls, resources): which service talks to which node",
              "connections: consumers (to:) and strong dependencies (which service talks to which node)")
    if b is not None:
        for f in b.frames:
            items: dict[str, object] = {"type": "frame", "from": f.producer, "to": f.to,
                                        "bus": f.bus, "cob_id": f.cob}
            if f.stats.extended:
                items["extended"] = True
            if f.conn == "SYNC" or f.producer == MASTER:
                items["inputs"] = []
            elif f.producer in b.node_names.values():
                items["inputs"] = ["SYNC"] if f.after == "SYNC" else []
            w.entry(f.conn, items)
    if broker is not None:
        for topic in broker.events:
            w.entry(topics[topic], {"type": "event", "from": "publisher", "to": [],
                                    "via": "mqtt", "topic": _q(topic)})
        for topic in broker.calls:
            w.entry(topics[topic], {"type": "call", "from": "server", "to": ["client"],
                                    "via": "mqtt", "topic": _q(topic)})


def _has_sync(b: _Bus) -> bool:
    return any(f.conn == "SYNC" for f in b.frames)


def _topic_ids(broker: LearnedBroker | None, taken: set[str]) -> dict[str, str]:
    """A connection id for each topic (``robot/event/X`` -> ``robot.event.X``),
    none the same as another or a frame's."""
    out: dict[str, str] = {}
    if broker is None:
        return out
    used = set(taken)
    for topic in [*broker.events, *broker.calls]:
        cid = base = safe_name(topic.replace("/", "."))
        n = 2
        while cid in used:
            cid, n = f"{base}_{n}", n + 1
        used.add(cid)
        out[topic] = cid
    return out


def _observers(w: _Writer, b: _Bus | None, services: list[LearnedService],
               broker: LearnedBroker | None, topics: dict[str, str], notes: list[str]) -> None:
    w.section("observers")
    if b is not None:
        _frame_observers(w, b, notes)
        _node_observers(w, b)
        _bus_observer(w, b)
    for s in services:
        _service_observers(w, s)
    if broker is not None:
        _broker_observers(w, broker, topics, notes)


def _oid(conn: str) -> str:
    return safe_name(conn.replace(".", "_"))


def _frame_observers(w: _Writer, b: _Bus, notes: list[str]) -> None:
    for f in b.frames:
        gaps = f.stats.gaps
        kind = rules.traffic(gaps)
        oid = _oid(f.conn)
        if kind is not rules.Traffic.PERIODIC:
            w.comment(f"{f.conn} ({_hex(f.stats.cob_id, f.stats.extended)}): {kind.value}, no "
                      f"periodic bound (gaps: {gaps.summary_ms()})")
            notes.append(f"{f.conn}: {kind.value} ({f.stats.frames} frames)")
        else:
            params: dict[str, object] = {"type": "periodic_frame", "frame": f.conn,
                                         "max_gap_ms": rules.max_gap_ms(gaps)}
            low = rules.min_gap_ms(gaps)
            rule = f"max = max(3 x p99.9 {gaps.quantile(0.999) * 1e3:.1f}, 1.5 x max)"
            if low is not None:
                params["min_gap_ms"] = low
                rule += f", min = min {gaps.min * 1e3:.1f} / 2 (strictly periodic)"
            if not f.stats.dlc_varies:
                params["dlc"] = f.stats.dlc
            w.comment(f"gaps: {gaps.summary_ms()}; {rule}")
            w.entry(oid if f.conn != "SYNC" else "sync", params)
        if f.after is not None and f.follow is not None:
            lat, st = f.follow.latency, f.follow
            w.comment(f"after {f.after}: {st.single} frames answered one, {st.multi} several, "
                      f"{st.extra} none; latency {lat.summary_ms()}; within = the max-gap rule")
            w.entry(f"{oid}_after_{_oid(f.after).lower()}", {
                "type": "conditional_frame", "frame": f.conn, "after": f.after,
                "within_ms": rules.max_gap_ms(lat)})


def _node_observers(w: _Writer, b: _Bus) -> None:
    for node_id, node in b.node_names.items():
        stats = b.learner.nodes[node_id]
        hb = b.learner.ids.get((0x700 + node_id, False))
        if hb is not None and hb.gaps.count:
            producer = rules.heartbeat_ms(hb.gaps)
            steady = stats.steady or (set(stats.states) - {NMTState.BOOTUP})
            items: dict[str, object] = {"type": "heartbeat", "node": node,
                                        "consumer_ms": rules.consumer_ms(hb.gaps, producer),
                                        "states": sorted(s.value for s in steady) or None,
                                        "mandatory": True}
            w.comment(f"heartbeat gaps: {hb.gaps.summary_ms()}; consumer_ms: 3 x heartbeat_ms "
                      "unless the max-gap rule needs more; states: those heard since it was "
                      "first operational")
            w.entry(f"{node}_heartbeat", items)
        if stats.emcy:
            w.comment(f"{stats.emcy} EMCY frames while learning: the recording was not healthy there")
        w.entry(f"{node}_emcy", {"type": "emcy", "node": node})


def _bus_observer(w: _Writer, b: _Bus) -> None:
    learner = b.learner
    rate = max(10, 2 * learner.peak_error_rate)
    w.comment(f"bus gaps: {learner.bus_gaps.summary_ms()}; silent = the max-gap rule; "
              f"error frames: {learner.error_frames}, at most {learner.peak_error_rate} in a "
              f"second; max rate = max(10, 2 x that)")
    w.entry(f"{b.bus}_state", {"type": "bus_state", "bus": b.bus, "max_error_rate": rate,
                               "silent_ms": rules.max_gap_ms(learner.bus_gaps)
                               if learner.bus_gaps.count >= rules.MIN_GAPS else None})


def _service_observers(w: _Writer, s: LearnedService) -> None:
    name = safe_name(s.name)
    w.entry(f"{name}_alive", {"type": "alive", "service": name})
    gaps = s.progress
    if gaps is not None and gaps.count >= rules.MIN_GAPS:
        w.comment(f"CPU time advanced: {gaps.summary_ms()}; within = the max-gap rule")
        w.entry(f"{name}_progress", {"type": "progress", "service": name,
                                     "within_ms": rules.max_gap_ms(gaps)})
    else:
        w.comment(f"no progress observer for {name}: its CPU time advanced too seldom while "
                  f"learning ({0 if gaps is None else gaps.count} times)")


def _broker_observers(w: _Writer, broker: LearnedBroker, topics: dict[str, str],
                      notes: list[str]) -> None:
    for topic, t in broker.events.items():
        kind = rules.traffic(t.gaps)
        if kind is not rules.Traffic.PERIODIC:
            w.comment(f"{topic}: {kind.value}, no periodic bound (gaps: {t.gaps.summary_ms()})")
            notes.append(f"{topic}: {kind.value} ({t.messages} messages)")
            continue
        w.comment(f"gaps: {t.gaps.summary_ms()}; max = the max-gap rule")
        w.entry(_oid(topics[topic]), {"type": "periodic_event", "event": topics[topic],
                                         "max_gap_ms": rules.max_gap_ms(t.gaps)})
    for topic, c in broker.calls.items():
        kind = rules.traffic(c.requests)
        if kind is not rules.Traffic.PERIODIC:
            w.comment(f"{topic}: calls {kind.value}, no periodic bound "
                      f"(gaps: {c.requests.summary_ms()})")
            notes.append(f"{topic}: calls {kind.value} ({c.calls} calls)")
            continue
        w.comment(f"calls: {c.requests.summary_ms()}; answers ({c.answered} of {c.calls}): "
                  f"{c.answers.summary_ms()}; both by the max-gap rule")
        w.entry(f"{_oid(topics[topic])}_calls", {
            "type": "periodic_call", "call": topics[topic], "client": "client",
            "max_gap_ms": rules.max_gap_ms(c.requests),
            "answer_within_ms": rules.max_gap_ms(c.answers) if c.answers.count else None})
