"""``candiag model check|show|import|export``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..model import Model, load_model
from ..model.types import CONNECTION_OBSERVERS


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("model", help="check, show, import or export a model")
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


def _do_check(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    print_warnings(model)
    warned = len(model.warnings)
    named = sum(not c.implicit for c in model.components.values())  # the file's
    print(f"{args.model}: ok ({named} components, "
          f"{len(model.connections)} connections, {len(model.observers)} observers"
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
