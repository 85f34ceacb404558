"""``candiag model check|show|import|export|learn``."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from ..model import Model, load_model
from ..model.types import CONNECTION_OBSERVERS, ObserverType
from .args import positive


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("model", help="check, show, import, export or learn a model")
    sub = parser.add_subparsers(dest="model_command", metavar="ACTION")
    sub.required = True

    check = sub.add_parser("check", help="validate a model (exit 0 good, 2 broken)")
    check.add_argument("model", help="model file (YAML)")
    check.set_defaults(func=_do_check)

    show = sub.add_parser("show", help="components, dependencies and observers")
    show.add_argument("model", help="model file (YAML)")
    fmt = show.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="print a JSON object")
    fmt.add_argument("--dot", action="store_true",
                     help="print a Graphviz graph (strong: solid, weak: dashed)")
    show.set_defaults(func=_do_show)

    imp = sub.add_parser("import", help="convert the paper's XML model format to YAML")
    imp.add_argument("xml", help="model file in the paper's XML format (Table 1)")
    imp.add_argument("-o", "--output", help="write the YAML here instead of stdout")
    imp.set_defaults(func=_do_import)

    exp = sub.add_parser("export", help="write a model in the paper's XML format")
    exp.add_argument("model", help="model file (YAML)")
    exp.add_argument("-o", "--output", help="write the XML here instead of stdout")
    exp.set_defaults(func=_do_export)

    learn = sub.add_parser(
        "learn", help="a draft model from a live bus, recorded logs, the broker and processes",
        description="Listen to a live bus (any python-can interface) or read recorded logs, "
                    "optionally subscribe to the broker and sample processes, and write a draft "
                    "model that passes model check: nodes, frames, topics and calls with "
                    "observers whose bounds come from the measured gaps (docs/learn.md). What "
                    "cannot be learned is marked FILL IN in the YAML and listed on stderr. "
                    "Exit 0 written, 2 usage or input error.")
    learn.add_argument("logs", nargs="*", metavar="LOG", help="recorded bus logs (candump .log, "
                       ".asc, .blf, .trc, .csv, ...)")
    learn.add_argument("--interface", help="listen live on this python-can interface")
    learn.add_argument("--channel", help="the live bus's channel")
    learn.add_argument("--duration", type=positive, metavar="S",
                       help="seconds to listen (live bus, broker, processes)")
    learn.add_argument("--broker", type=_host_port, metavar="HOST:PORT",
                       help="subscribe to this MQTT broker while listening")
    learn.add_argument("--topics", default="#", metavar="PATTERN",
                       help="MQTT topic filter to subscribe to (default #: all)")
    learn.add_argument("--service", action="append", default=[], type=_name_value,
                       metavar="NAME=PATTERN", help="a service found by its name or command "
                       "line (repeatable)")
    learn.add_argument("--unit", action="append", default=[], metavar="UNIT",
                       help="a service run by this systemd unit (repeatable)")
    learn.add_argument("--eds", action="append", default=[], type=_node_eds,
                       metavar="NODE_ID=FILE", help="the EDS of a node: its product name and "
                       "PDO COB-IDs (repeatable)")
    learn.add_argument("--dbc", action="append", default=[], metavar="FILE",
                       help="a DBC file: message and node names (needs cantools; repeatable)")
    learn.add_argument("--name", default="learned", help="the model's name (default learned)")
    learn.add_argument("-o", "--output", metavar="OUT.yaml",
                       help="write the model here (default stdout)")
    learn.add_argument("--force", action="store_true", help="overwrite OUT.yaml if it exists")
    learn.set_defaults(func=_do_learn)


def _do_check(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    print_warnings(model)
    warned = len(model.warnings)
    named = sum(not c.implicit for c in model.components.values())  # the file's
    watching = sum(not o.params.get("implicit") for o in model.observers.values())
    print(f"{args.model}: ok ({named} components, "
          f"{len(model.connections)} connections, {watching} observers"
          + (f", {warned} warning{'s' if warned != 1 else ''})" if warned else ")"))
    return 0


def print_warnings(model: Model) -> None:
    """The model's warnings (a program not found, ...), one a line on stderr."""
    for line in model.warnings:
        print(line, file=sys.stderr)


def model_json(model: Model) -> dict:
    """The documented ``model show --json`` object."""
    components = []
    for cid, comp in model.components.items():
        components.append({
            "id": cid,
            "kind": comp.kind.value,
            "depends_strong": model.strong_dependencies(cid),
            "depends_weak": model.weak_dependencies(cid),
            "prior": comp.prior,
            "fault_mode": comp.fault_mode.value,
            "modes": [{"name": m.name, "prior": m.prior, "outputs": "fail" if m.outputs_fail else "free",
                       "seen_by": sorted(t.value for t in m.seen_by), "restart": m.restart}
                      for m in comp.fault_modes],
            "restartable": comp.restartable,
            "implicit": comp.implicit,
        })
    connections = [
        {"id": c.id, "type": c.type.value, "strong": c.strong, "producer": c.producer,
         "consumers": list(c.consumers), "via": c.via, "inputs": list(c.inputs),
         "topic": c.topic, "cob_id": c.cob_id}
        for c in model.connections.values()]
    observers = [
        {"id": o.id, "type": o.type.value, "producer": model.observer_producer(o),
         "connection": o.connection, "component": o.component, "extra": list(o.extra),
         "suspects": list(o.suspects),
         "params": {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in o.params.items() if v is not None}}
        for o in model.observers.values()]
    return {"name": model.name, "settle_ms": model.derived_settle_ms(),
            "components": components, "connections": connections, "observers": observers}


def _do_show(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if args.json:
        json.dump(model_json(model), sys.stdout, indent=2, default=_json_default)
        print()
    elif args.dot:
        print(_dot(model))
    else:
        print(_text(model))
    return 0


def _json_default(value: object) -> object:
    if hasattr(value, "value"):
        return value.value  # enums
    return str(value)


def _text(model: Model) -> str:
    lines = [f"model {model.name}: {len(model.components)} components, "
             f"{len(model.connections)} connections, {len(model.observers)} observers, "
             f"settle {model.derived_settle_ms():g} ms", "", "components:"]
    width = max((len(c) for c in model.components), default=4)
    for cid, comp in model.components.items():
        strong = ", ".join(model.strong_dependencies(cid)) or "-"
        weak = ", ".join(model.weak_dependencies(cid)) or "-"
        line = f"  {cid:<{width}}  {comp.kind.value:<12}  strong: {strong:<28}  weak: {weak}"
        if comp.implicit:
            line = f"{line}  (implicit: {comp.params.get('description')}, not restartable)"
        lines.append(line)
    lines += ["", "observers:"]
    width = max((len(o) for o in model.observers), default=4)
    for oid, obs in model.observers.items():
        target = obs.connection if obs.type in CONNECTION_OBSERVERS else obs.component
        if obs.type is ObserverType.FOREIGN_FRAMES:
            target = f"{obs.params['frame']} for frames beside its cadence"
        lines.append(f"  {oid:<{width}}  {obs.type.value:<17}  watches {target} "
                     f"(produced by {model.observer_producer(obs)})")
    return "\n".join(lines)


def _dot(model: Model) -> str:
    shapes = {"service": "box", "canopen_node": "component", "can_node": "component",
              "bus": "hexagon", "broker": "hexagon"}
    lines = [f'digraph "{model.name}" {{', "  rankdir=BT;"]
    for cid, comp in model.components.items():
        lines.append(f'  "{cid}" [shape={shapes[comp.kind.value]}];')
    for conn in model.connections.values():
        style = "solid" if conn.strong else "dashed"
        for consumer in conn.consumers:
            if conn.strong:  # a call: drawn from the client to the server, as in the paper
                lines.append(f'  "{consumer}" -> "{conn.producer}" [style={style}, label="{conn.id}"];')
            else:
                lines.append(f'  "{conn.producer}" -> "{consumer}" [style={style}, label="{conn.id}"];')
    lines.append("}")
    return "\n".join(lines)


def _do_import(args: argparse.Namespace) -> int:
    from ..model.xmlformat import xml_to_yaml_text

    path = Path(args.xml)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        print(f"error: {path}: {exc.strerror}", file=sys.stderr)
        return 2
    yaml_text = xml_to_yaml_text(text, str(path))
    _write(yaml_text, args.output)
    return 0


def _do_export(args: argparse.Namespace) -> int:
    from ..model.xmlformat import model_to_xml

    _write(model_to_xml(load_model(args.model)), args.output)
    return 0


def _write(text: str, output: str | None) -> None:
    if output:
        Path(output).write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
    else:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (port 1..65535), got {text!r}")
    return host.strip("[]"), int(port)


def _name_value(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=PATTERN, got {text!r}")
    return name, value


def _node_eds(text: str) -> tuple[int, str]:
    node, sep, path = text.partition("=")
    if not sep or not node.isdigit() or not 1 <= int(node) <= 127 or not path:
        raise argparse.ArgumentTypeError(f"expected NODE_ID=FILE (node id 1..127), got {text!r}")
    return int(node), path


def _do_learn(args: argparse.Namespace) -> int:
    from ..learn import LearnRequest, learn

    out = Path(args.output) if args.output else None
    if out is not None and out.exists() and not args.force:
        print(f"error: {out} exists (--force overwrites it)", file=sys.stderr)
        return 2
    req = LearnRequest(logs=args.logs, interface=args.interface, channel=args.channel,
                       duration=args.duration, broker=args.broker, topics=args.topics,
                       services=args.service, units=args.unit, eds=args.eds, dbc=args.dbc,
                       model_dir=out.resolve().parent if out is not None else None,
                       name=args.name)
    problems = req.problems()
    if problems:
        for line in problems:
            print(f"error: {line}", file=sys.stderr)
        return 2
    result = learn(req)
    if out is None:
        with tempfile.TemporaryDirectory() as tmp:  # checked before it is printed
            check = Path(tmp) / "learned.yaml"
            check.write_text(result.text, encoding="utf-8")
            load_model(str(check))
        sys.stdout.write(result.text)
    else:
        out.write_text(result.text, encoding="utf-8")
        load_model(str(out))  # the draft passes model check as it is (else: exit 2, problems)
    for line in result.notes:
        print(f"learned: {line}", file=sys.stderr)
    for line in result.todo:
        print(f"fill in: {line}", file=sys.stderr)
    where = str(out) if out is not None else "the model"
    count = len(result.todo)
    print(f"learned: {where}: {count} place{'s' if count != 1 else ''} marked FILL IN to complete",
          file=sys.stderr)
    return 0
