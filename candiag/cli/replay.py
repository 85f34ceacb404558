"""``candiag replay MODEL LOGFILE [--json]``: what broke, when, and what the
agent would have blamed, from a recorded bus log."""

from __future__ import annotations

import argparse
import json
import sys

from ..model import load_model
from ..replay import read_log, replay


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay", help="diagnose after the fact from a recorded bus log",
        description="Feed a bus log (candump .log, .asc, .blf, .trc, .csv, ... anything "
                    "python-can's LogReader reads) through the model's bus-level observers "
                    "with the recorded times; print each observer violated and recovered and "
                    "each diagnosis the agent would have made. No repair. Exit 0 no fault, "
                    "1 faults diagnosed, 2 error.")
    parser.add_argument("model", help="model file (YAML)")
    parser.add_argument("log", help="recorded bus log")
    parser.add_argument("--bus", help="model bus the log was recorded on (default: the first)")
    parser.add_argument("--settle-ms", type=float, help="settle time (default: the model's)")
    parser.add_argument("--json", action="store_true", help="one JSON object a line")
    parser.set_defaults(func=_do_replay)


def _do_replay(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if args.bus is not None and args.bus not in model.components:
        print(f"error: unknown bus {args.bus}", file=sys.stderr)
        return 2
    settle = args.settle_ms / 1e3 if args.settle_ms is not None else None
    timeline, engine, error = replay(model, read_log(args.log), settle, args.bus)
    if error is not None:
        print(f"error: {error} (what was read before still counts)", file=sys.stderr)
        if engine.frames == 0:
            return 2
    for event in timeline:
        if args.json:
            print(json.dumps(event.to_json()))
        else:
            print(_line(event))
    if not args.json:
        print(f"{engine.frames} frames over {engine.now:.3f} s, settle {engine.monitor.settle_s * 1e3:g} ms")
    diagnosed = [e for e in timeline if e.event == "diagnosis"]
    return 1 if diagnosed and diagnosed[-1].components else 0


def _line(event) -> str:
    t = f"{event.t:10.3f}s"
    if event.event == "diagnosis":
        comps = ", ".join(f"AB({c})" for c in event.components) or "no AB"
        return f"{t}  diagnosis   {comps}  ({event.detail}; violated: {', '.join(event.extra['violated'])})"
    if event.event == "error":
        return f"{t}  error       {event.detail}"
    return f"{t}  {event.event:<10}  {event.observer}: {event.detail}"
