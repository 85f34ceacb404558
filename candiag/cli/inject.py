"""``candiag inject FAULT``: pull one fault on a running demo."""

from __future__ import annotations

import argparse

from ..agent.control import query


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from ..demo.robot import FAULTS

    parser = subparsers.add_parser(
        "inject", help="pull one fault on a running demo",
        description="Faults: " + "; ".join(f"{f.name} ({f.description})" for f in FAULTS)
                    + ". The demo must be running (candiag demo --keep-running).")
    parser.add_argument("fault", help="the fault to pull")
    parser.add_argument("--socket", help="the demo's control socket")
    parser.set_defaults(func=_do_inject)


def _do_inject(args: argparse.Namespace) -> int:
    import sys

    from ..demo.robot import FAULTS_BY_NAME
    from ..demo.run import demo_socket_path

    if args.fault not in FAULTS_BY_NAME:
        print(f"error: unknown fault {args.fault}; known faults: {', '.join(FAULTS_BY_NAME)}",
              file=sys.stderr)
        return 2
    answer = query(args.socket or demo_socket_path(), {"cmd": "inject", "fault": args.fault})
    if "error" in answer:
        print(f"error: {answer['error']}", file=sys.stderr)
        return 2
    print(f"injected: {args.fault}")
    return 0
