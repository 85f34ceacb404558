"""``candiag replay MODEL LOGFILE [--json]``: what broke, when, and what the
agent would have blamed, from a recorded bus log."""

from __future__ import annotations

import argparse
import json
import math
import sys

from ..model import load_model
from .args import positive
from ..model.types import Kind
from ..replay import LogError, ReplayEngine, TimelineEvent, read_log, replay


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay", help="diagnose after the fact from a recorded bus log",
        description="Feed a bus log (candump .log, .asc, .blf, .trc, .csv, ... anything "
                    "python-can's LogReader reads, optionally .gz; '-' standard input) through "
                    "the model's bus-level observers with the recorded times; print each observer "
                    "violated and recovered and each diagnosis the agent would have made, then "
                    "a summary. No repair. Exit 1 if a fault was diagnosed anywhere in the "
                    "recording, else 2 if any part of it could not be read (or on an error), "
                    "else 0.")
    parser.add_argument("model", help="model file (YAML)")
    parser.add_argument("log", help="recorded bus log ('-': standard input)")
    parser.add_argument("--bus", help="model bus the log was recorded on (default: the first)")
    parser.add_argument("--settle-ms", type=positive, help="settle time (default: the model's)")
    parser.add_argument("--end", type=float, metavar="SECONDS",
                        help="the recording went on to SECONDS (the clock of 't'): judge the "
                             "silence after the last frame up to there (default: the end the "
                             "format records, BLF's header or an .asc's last line, else the last frame)")
    parser.add_argument("--format", help="the log's format where its name does not tell "
                                         "(log, asc, blf, csv, trc; log.gz, ...; '-' defaults to log)")
    parser.add_argument("--json", action="store_true", help="one JSON object a line")
    parser.set_defaults(func=_do_replay)


def _do_replay(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    if args.bus is not None and (args.bus not in model.components
                                 or model.components[args.bus].kind is not Kind.BUS):
        buses = sorted(c for c, comp in model.components.items() if comp.kind is Kind.BUS)
        print(f"error: unknown bus {args.bus} (the model's: {', '.join(buses) or 'none'})", file=sys.stderr)
        return 2
    if args.end is not None and not (math.isfinite(args.end) and args.end >= 0):
        print(f"error: --end {args.end}: expected seconds >= 0", file=sys.stderr)
        return 2
    try:
        log = read_log(args.log, args.format)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    settle = args.settle_ms / 1e3 if args.settle_ms is not None else None

    def show(event: TimelineEvent) -> None:  # as found: the timeline is not kept
        print(json.dumps(event.to_json()) if args.json else _line(event))

    _, engine, error = replay(model, log, settle, args.bus, args.end, sink=show)
    if error is not None:
        print(f"error: {error} (what was read before still counts)", file=sys.stderr)
    summary = {**engine.summary(), "lines": log.lines, "skipped_lines": log.skipped,
               "bad_lines": [b.to_json() for b in log.bad], "read_error": error}
    if args.json:
        print(json.dumps(TimelineEvent(summary["judged_to_s"], "summary", extra=summary).to_json()))
    else:
        _print_summary(engine, summary, log.unit)
    if engine.faults:
        return 1
    unreadable = log.unreadable or engine.timestamps.counts["not_a_time"] or engine.frames == 0
    return 2 if unreadable else 0


def _line(event: TimelineEvent) -> str:
    t = f"{event.t:10.3f}s"
    if event.event == "diagnosis":
        comps = ", ".join(f"AB({c})" for c in event.components or ()) or "no AB"
        more = f"; unexplained: {', '.join(event.extra['unexplained'])}" if event.extra.get("unexplained") else ""
        if event.extra.get("settled") is False:
            more += "; not settled: the log ended first"
        return f"{t}  diagnosis   {comps}  ({event.detail}; violated: {', '.join(event.extra['violated'])}{more})"
    if event.event == "error":
        return f"{t}  error       {event.detail}"
    return f"{t}  {event.event:<10}  {event.observer}: {event.detail}"


def _print_summary(engine: ReplayEngine, summary: dict, unit: str) -> None:
    print(f"{engine.frames} frames over {engine.last_frame:.3f} s, settle {engine.monitor.settle_s * 1e3:g} ms")
    if summary["end_from"] is not None:
        print(f"judged to {summary['judged_to_s']:.3f} s, the end of the recording ({summary['end_from']})")
    elif engine.frames:
        print(f"the log ends at its last frame ({engine.last_frame:.3f} s): the silence after it was "
              "not judged (--end SECONDS judges up to where the recording went on)")
    if summary["waiting"]:
        print(f"still waiting when the log ended: {', '.join(summary['waiting'])}")
    if summary["skipped_lines"]:
        first = "; ".join(f"{unit} {b['line']}: {b['reason']}" for b in summary["bad_lines"])
        print(f"skipped {summary['skipped_lines']} unreadable {unit}(s) of {summary['lines']}: {first}")
    stamps = summary["timestamps"]
    if any(stamps[k] for k in ("not_a_time", "back", "ahead")):
        first = "; ".join(f"{'line ' + str(i['line']) if 'line' in i else 'frame ' + str(i['frame'])}: "
                          f"{i['detail']}" for i in stamps["first"])
        print(f"timestamps judged by arrival: {stamps['not_a_time']} not a time, {stamps['back']} "
              f"going back, {stamps['ahead']} jumping ahead: {first}")
    if not engine.frames:
        print("no frame was read: nothing was judged")
