"""``candiag run MODEL``, ``candiag status``, ``candiag check MODEL``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from ..agent.control import default_socket_path, query
from ..errors import CandiagError
from ..model import load_model
from ..model.trust import check_model_trust
from ..paths import state_dir
from ..report import render_report
from .args import positive
from .model import print_warnings


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    run = subparsers.add_parser(
        "run", help="run the agent: watch, diagnose, repair",
        description="The paper's loop at runtime: observers watch the buses, the event channel "
                    "and the processes; once no observer changed for the settle time the kernel "
                    "diagnoses and the repair plan is executed. Stops cleanly on SIGINT/SIGTERM.")
    run.add_argument("model", help="model file (YAML)")
    run.add_argument("--dry-run", action="store_true", help="diagnose and plan, change nothing")
    run.add_argument("--event-log", default=str(state_dir() / "events.jsonl"),
                     help="append-only JSON-lines event log (default: %(default)s)")
    run.add_argument("--socket", default=None,
                     help=f"control socket for 'candiag status' (default: {default_socket_path()})")
    run.add_argument("--log-dir", default=str(state_dir() / "logs"),
                     help="per-service output logs (default: %(default)s)")
    run.add_argument("--trust-model", action="store_true",
                     help="run a model (or EDS file) that other users can change: for "
                          "development only (its commands run as this user)")
    run.add_argument("--settle-ms", type=positive, help="settle time (default: from the observers)")
    run.add_argument("--launch", action="store_true",
                     help="start the model's process services that are not running")
    run.add_argument("--stop-on-exit", action="store_true",
                     help="stop the services candiag supervises when it exits")
    _set_option(run)
    run.set_defaults(func=_do_run)

    status = subparsers.add_parser(
        "status", help="health report of a running agent",
        description="Ask a running agent. Exit 0 all healthy (every observer ok), 1 faults "
                    "present or observers still unknown, 2 error (no agent, bad arguments).")
    status.add_argument("--socket", default=None,
                        help=f"the agent's control socket (default: {default_socket_path()}, or "
                             f"a running demo's where no agent's is there)")
    status.add_argument("--json", action="store_true", help="print the report object")
    status.add_argument("--watch", nargs="?", type=positive, const=1.0, metavar="S",
                        help="refresh in place every S seconds (default 1)")
    status.set_defaults(func=_do_status)

    check = subparsers.add_parser(
        "check", help="health report without an agent",
        description="Listen on the model's buses and event channel and sample its processes for "
                    "S seconds, then report. Nothing is changed. Exit 0 all healthy (every "
                    "observer ok), 1 faults present or observers still unknown, 2 error.")
    check.add_argument("model", help="model file (YAML)")
    check.add_argument("--duration", type=positive, default=2.0, metavar="S", help="seconds (default 2)")
    check.add_argument("--json", action="store_true", help="print the report object")
    _set_option(check)
    check.set_defaults(func=_do_check)


def _set_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--set", action="append", default=[], metavar="COMPONENT.PARAM=VALUE",
                        help="override a bus's interface/channel/bitrate or a broker's host/port "
                             "(e.g. --set can0.interface=socketcan --set can0.channel=vcan0)")


def _model(args: argparse.Namespace):
    from ..model.overrides import apply_overrides

    model = load_model(args.model)
    print_warnings(model)
    if not getattr(args, "trust_model", True):  # (check runs none of its commands)
        check_model_trust(args.model, model)
    return apply_overrides(model, args.set)


def _do_run(args: argparse.Namespace) -> int:
    from ..agent.runner import Agent

    model = _model(args)
    agent = Agent(model, event_log=args.event_log, socket_path=args.socket or default_socket_path(),
                  log_dir=args.log_dir, dry_run=args.dry_run,
                  settle_s=args.settle_ms / 1e3 if args.settle_ms else None,
                  launch=args.launch, stop_on_exit=args.stop_on_exit)
    agent.run()
    return 0


def _status_socket(args: argparse.Namespace) -> Path:
    """--socket, else $CANDIAG_SOCKET or the default, else a running
    demo's control socket when nothing is at the default."""
    if args.socket:
        return Path(args.socket)
    path = default_socket_path()
    if "CANDIAG_SOCKET" not in os.environ and not path.exists():
        from ..demo.run import demo_socket_path

        if demo_socket_path().exists():
            return demo_socket_path()
    return path


def _status(path: Path) -> dict:
    """The agent's report, checked for what the exit status and the text
    rest on: a malformed one is an error, never a traceback."""
    report = query(path, {"cmd": "status"})
    if "error" in report:
        raise CandiagError(f"the agent answered: {report['error']}")
    if not isinstance(report.get("healthy"), bool):
        raise CandiagError(f"the agent on {path} sent a malformed report: 'healthy' is "
                           f"{report.get('healthy')!r}, not true or false")
    return report


def _render(report: dict, path: Path) -> str:
    try:
        return render_report(report)
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as exc:
        raise CandiagError(f"the agent on {path} sent a malformed report: "
                           f"{type(exc).__name__} {exc}") from exc


def _do_status(args: argparse.Namespace) -> int:
    path = _status_socket(args)
    if args.watch is not None:
        try:
            while True:
                report = _status(path)
                sys.stdout.write("\x1b[H\x1b[2J" + _render(report, path) + "\n")
                sys.stdout.flush()
                time.sleep(max(0.1, args.watch))
        except KeyboardInterrupt:
            return 0
    report = _status(path)
    if args.json:
        _print(report, True)
    else:
        print(_render(report, path))
    return 0 if report["healthy"] else 1


def _do_check(args: argparse.Namespace) -> int:
    from ..agent.runner import Agent

    if args.duration <= 0:
        print("error: --duration must be above 0", file=sys.stderr)
        return 2
    model = _model(args)
    with tempfile.TemporaryDirectory(prefix="candiag-check-") as tmp:
        agent = Agent(model, event_log=Path(tmp) / "events.jsonl", socket_path=None,
                      log_dir=Path(tmp) / "logs", dry_run=True)
        agent.run(duration_s=args.duration)
        report = agent.report()
    report.pop("agent", None)
    _print(report, args.json)
    return 0 if report.get("healthy") else 1


def _print(report: dict, as_json: bool) -> None:
    if as_json:
        json.dump(report, sys.stdout, indent=2, default=str)
        print()
    else:
        print(render_report(report))
