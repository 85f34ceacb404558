"""``candiag emulate MODEL [--interface IF] [--channel CH] [--nodes a,b]
[--control stdin]``: the model's emulated CANopen nodes on its bus.

Every node with ``emulate: true`` (or those named by ``--nodes``) runs as a
CiA 301 device (:mod:`candiag.emulate`) with its EDS, node id and heartbeat
period, and the behaviour of its name when that is ``drive`` or ``sonar``.
One line is printed per node started; SIGINT or SIGTERM stops them cleanly
(exit 0). ``--interface``/``--channel`` replace the model bus's (the nodes
must then be on one bus).

With ``--control stdin`` each line on stdin is a JSON object that pulls a
node's fault switch, e.g. ``{"node": "drive", "fault": "silence", "on":
true}``; see :data:`FAULTS` for the faults and their arguments. Each line is
answered on stdout (``applied: ...``) or stderr (``error: control ...``); a
bad line does not stop the emulation, nor does the end of stdin.

Exit status: 0 stopped by a signal, 2 usage, model or bus error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import selectors
import signal
import sys
import time
from dataclasses import dataclass
from types import MappingProxyType
from typing import Collection, Mapping

import can

from ..bus.source import open_bus
from ..emulate import BEHAVIOURS, EmulatedNetwork, EmulatedNode, NodeSpec, run_nodes
from ..emulate.faults import BABBLE_RATE_HZ
from ..errors import CandiagError
from ..model import load_model
from ..model.types import Component, Kind, Model, NMTState

#: fault -> its arguments and their defaults (None: worked out per node)
FAULTS: Mapping[str, Mapping[str, object]] = MappingProxyType({
    "silence": {},
    "mute": {},
    "stop_heartbeat": {},
    "ignore_nmt": {},
    "babble": {"cob_id": None, "rate_hz": BABBLE_RATE_HZ},  # cob_id: the node's TPDO1 (0x180+id)
    "preop": {},
    "stopped": {},
    "emcy": {"code": 0x1000, "register": 0x01},
    "clear": {},
    "corrupt_pdo": {"tpdo": 1, "dlc": 0},
})
#: faults that are actions: only ``on: true`` makes sense
ONE_WAY = frozenset({"preop", "stopped", "clear"})
POLL_S = 0.1


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "emulate", help="run the model's emulated CANopen nodes on a bus",
        description="Run every emulated node of the model (emulate: true) as a CiA 301 device on "
                    "the model's bus, or on the one given, until SIGINT or SIGTERM. Exit 0 when "
                    "stopped, 2 on a usage, model or bus error.")
    parser.add_argument("model", help="model file (YAML)")
    parser.add_argument("--interface", help="python-can interface instead of the model bus's")
    parser.add_argument("--channel", help="channel instead of the model bus's")
    parser.add_argument("--nodes", type=lambda s: [x for x in s.split(",") if x],
                        help="only these nodes (comma separated)")
    parser.add_argument("--control", choices=["stdin"],
                        help="read fault switches as JSON lines on stdin")
    parser.set_defaults(func=_do_emulate)


# -- control lines -------------------------------------------------------------------


@dataclass(frozen=True)
class ControlCommand:
    node: str
    fault: str
    on: bool = True
    args: Mapping[str, object] = dataclasses.field(default_factory=dict)


def _integer(value: object, key: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{key} must be an integer, got {json.dumps(value)}")
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        try:
            return int(value, 0)
        except ValueError:
            pass
    raise ValueError(f"{key} must be an integer (or a string like \"0x182\"), got {json.dumps(value)}")


def parse_control(line: str, nodes: Collection[str]) -> ControlCommand:
    """One control line; ValueError says what is wrong with it."""
    try:
        doc = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"expected a JSON object, got {json.dumps(doc)}")
    node, fault, on = doc.pop("node", None), doc.pop("fault", None), doc.pop("on", True)
    if node not in nodes:
        raise ValueError(f"unknown node {json.dumps(node)} (running: {', '.join(sorted(nodes))})")
    if fault not in FAULTS:
        raise ValueError(f"unknown fault {json.dumps(fault)} (known: {', '.join(FAULTS)})")
    if not isinstance(on, bool):
        raise ValueError(f"on must be true or false, got {json.dumps(on)}")
    if fault in ONE_WAY and not on:
        raise ValueError(f"{fault} is an action, not a switch: only \"on\": true")
    known = FAULTS[fault]
    unknown = sorted(set(doc) - set(known))
    if unknown:
        allowed = ", ".join(["node", "fault", "on", *known])
        raise ValueError(f"unknown key {', '.join(unknown)} for {fault} (known: {allowed})")
    args: dict[str, object] = {}
    for key, default in known.items():
        value = doc.get(key, default)
        if value is None:
            continue
        if key == "rate_hz":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise ValueError(f"rate_hz must be a positive number, got {json.dumps(value)}")
            args[key] = float(value)
        else:
            args[key] = _integer(value, key)
    return ControlCommand(str(node), str(fault), on, MappingProxyType(args))


def apply_control(command: ControlCommand, nodes: Mapping[str, EmulatedNode]) -> str:
    """Pull the switch; returns the ``applied: ...`` line. ValueError from a
    switch (a COB-ID or DLC out of range) passes through."""
    node = nodes[command.node]
    a = command.args
    faults, on, fault = node.faults, command.on, command.fault
    shown = dict(a)
    if fault == "silence":
        faults.silence(on)
    elif fault == "mute":
        faults.mute(on)
    elif fault == "stop_heartbeat":
        faults.stop_heartbeat(on)
    elif fault == "ignore_nmt":
        faults.ignore_nmt(on)
    elif fault == "babble":
        if on:
            cob_id = int(a.get("cob_id", 0x180 + node.node_id))  # type: ignore[call-overload]
            faults.babble(cob_id, float(a["rate_hz"]))  # type: ignore[arg-type]
            shown["cob_id"] = cob_id
        else:
            faults.stop_babble()
            shown = {}
    elif fault == "preop":
        node.fall_to(NMTState.PRE_OPERATIONAL)
    elif fault == "stopped":
        node.fall_to(NMTState.STOPPED)
    elif fault == "emcy":
        if on:
            node.raise_emcy(int(a["code"]), int(a["register"]))  # type: ignore[call-overload]
        else:
            node.clear_emcy()
            shown = {}
    elif fault == "clear":
        faults.clear()
    elif fault == "corrupt_pdo":
        faults.corrupt_tpdo_length(int(a["tpdo"]), int(a["dlc"]) if on else None)  # type: ignore[call-overload]
        if not on:
            shown = {"tpdo": a["tpdo"]}
    extra = "".join(f" {k}={_show(k, v)}" for k, v in shown.items())
    return f"applied: node={command.node} fault={fault} on={str(on).lower()}{extra}"


def _show(key: str, value: object) -> str:
    if key in ("cob_id", "code") and isinstance(value, int):
        return f"0x{value:03X}" if key == "cob_id" else f"0x{value:04X}"
    return f"{value:g}" if isinstance(value, float) else str(value)


# -- the command ------------------------------------------------------------------------


class _Usage(CandiagError):
    pass


def _chosen(model: Model, names: list[str] | None) -> list[Component]:
    emulated = [c for c in model.components.values()
                if c.kind is Kind.CANOPEN_NODE and c.params.get("emulate")]
    if names is None:
        chosen = emulated
    else:
        by_name = {c.id: c for c in emulated}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise _Usage(f"unknown node {', '.join(unknown)}; emulated nodes of {model.name}: "
                         f"{', '.join(by_name) or 'none'}")
        chosen = [by_name[n] for n in dict.fromkeys(names)]
    if not chosen:
        raise _Usage(f"model {model.name} has no emulated nodes (emulate: true)")
    for comp in chosen:
        if not comp.params.get("eds"):
            raise _Usage(f"node {comp.id} has no EDS file: an emulated node needs one")
    return chosen


def _buses(model: Model, chosen: list[Component], interface: str | None,
           channel: str | None) -> dict[str, Component]:
    ids = list(dict.fromkeys(str(c.params["bus"]) for c in chosen))
    if (interface or channel) and len(ids) > 1:
        raise _Usage(f"--interface/--channel need the nodes on one bus; they are on {', '.join(ids)}")
    buses = {}
    for bus_id in ids:
        comp = model.components[bus_id]
        override = {k: v for k, v in (("interface", interface), ("channel", channel)) if v}
        if override:
            comp = dataclasses.replace(comp, params=MappingProxyType({**comp.params, **override}))
        buses[bus_id] = comp
    return buses


def _spec(comp: Component) -> NodeSpec:
    behaviour = comp.id if comp.id in BEHAVIOURS else None
    return NodeSpec(comp.id, int(comp.params["node_id"]), str(comp.params["eds"]),  # type: ignore[call-overload]
                    int(comp.params.get("heartbeat_ms") or 0), behaviour)  # type: ignore[call-overload]


def _do_emulate(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    try:
        chosen = _chosen(model, args.nodes)
        buses = _buses(model, chosen, args.interface, args.channel)
    except _Usage as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = _Flag()
    opened: list[can.BusABC] = []
    networks: list[EmulatedNetwork] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for bus_id, bus_comp in buses.items():
            bus = open_bus(bus_comp)
            opened.append(bus)
            specs = [_spec(c) for c in chosen if c.params["bus"] == bus_id]
            networks.append(run_nodes(specs, bus))
            for spec in specs:
                print(f"started: node={spec.name} node_id={spec.node_id} bus={bus_id} "
                      f"interface={bus_comp.params['interface']} channel={bus_comp.params['channel']} "
                      f"heartbeat_ms={spec.heartbeat_ms} behaviour={spec.behaviour or '-'}", flush=True)
        nodes = {node.name: node for network in networks for node in network}
        if args.control == "stdin":
            _control_loop(stop, nodes)
        while not stop.wait(POLL_S):
            pass
        print(f"stopping: {len(nodes)} node{'s' if len(nodes) != 1 else ''}", flush=True)
    finally:
        for network in networks:
            network.stop()
        for bus in opened:
            bus.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


class _Flag:
    """Set from a signal handler. Not a threading.Event: its set() takes the
    lock that Event.wait() holds for a moment on every wake-up, and a signal
    that lands in that moment deadlocks the main thread in its own handler
    (the emulator then never stopped on SIGTERM, now and then)."""

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        if not self._set:
            time.sleep(timeout)  # a signal's handler runs at once; the sleep goes on to its end
        return self._set


def _control_loop(stop: _Flag, nodes: Mapping[str, EmulatedNode]) -> None:
    """Read control lines from stdin until a signal or the end of stdin."""
    fd = sys.stdin.fileno()
    buffer = b""
    number = 0
    with selectors.DefaultSelector() as selector:
        selector.register(fd, selectors.EVENT_READ)
        while not stop.is_set():
            if not selector.select(POLL_S):
                continue
            chunk = os.read(fd, 4096)
            if not chunk:
                print("control closed: end of stdin", file=sys.stderr, flush=True)
                return
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for raw in lines:
                number += 1
                text = raw.decode("utf-8", "replace").strip()
                if text:
                    _control_line(number, text, nodes)


def _control_line(number: int, text: str, nodes: Mapping[str, EmulatedNode]) -> None:
    try:
        print(apply_control(parse_control(text, nodes), nodes), flush=True)
    except ValueError as exc:
        print(f"error: control line {number}: {exc}", file=sys.stderr, flush=True)
    except Exception as exc:  # noqa: BLE001 - a control line must not end the emulation
        print(f"error: control line {number}: failed: {exc!r}", file=sys.stderr, flush=True)
