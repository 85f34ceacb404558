"""``candiag demo [--faults a,b] [--json]``: the whole mission live on the
emulated robot (nodes, services, broker, agent) on the embedded default bus;
``candiag demo --offline [MODEL]``: the paper's scenarios simulated over a
model, diagnosed and planned, without a robot."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..diagnosis import Kernel
from ..model import load_model
from ..repair import plan_repair
from ..scenarios import scenarios_for
from .agent import add_metrics_option
from .args import positive

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "robot.yaml"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    from ..demo.robot import FAULTS

    parser = subparsers.add_parser(
        "demo", help="the emulated robot live: faults pulled, diagnosed, repaired",
        description="Starts the emulated robot of models/robot.yaml (CANopen drive and sonar, "
                    "the paper's services, an MQTT broker) on vcan0, or else in a private network "
                    "namespace with python-can's udp_multicast, starts the agent, and pulls the "
                    "faults one after another: " + ", ".join(f.name for f in FAULTS) + ". "
                    "Exit 0 when every fault was diagnosed correctly and recovered.")
    parser.add_argument("model", nargs="?", default=str(DEFAULT_MODEL),
                        help="with --offline: the model (default: models/robot.yaml)")
    parser.add_argument("--offline", action="store_true",
                        help="no robot: simulate each scenario over the model, diagnose, plan")
    parser.add_argument("--faults", type=lambda s: [x for x in s.split(",") if x],
                        help="only these faults (comma separated; 'none' for none)")
    parser.add_argument("--keep-running", action="store_true",
                        help="after the faults, keep the robot running for candiag inject")
    parser.add_argument("--settle-ms", type=positive, help="the agent's settle time")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_metrics_option(parser)
    parser.add_argument("--plot", type=Path, metavar="DIR",
                        help="write a timeline picture of each fault, DIR/FAULT.svg (needs "
                             "matplotlib: pip install 'candiag[plot]')")
    parser.set_defaults(func=_do_demo)


def _do_demo(args: argparse.Namespace) -> int:
    if args.offline:
        return _do_offline(args)
    import sys

    from ..demo import environment
    from ..demo.robot import FAULTS, FAULTS_BY_NAME
    from ..demo.run import run_demo

    faults = [f.name for f in FAULTS] if args.faults is None else [f for f in args.faults if f != "none"]
    unknown = [f for f in faults if f not in FAULTS_BY_NAME]
    if unknown:
        print(f"error: unknown fault {', '.join(unknown)}; known faults: "
              f"{', '.join(FAULTS_BY_NAME)}", file=sys.stderr)
        return 2
    if args.plot is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print("error: --plot needs matplotlib: pip install 'candiag[plot]'", file=sys.stderr)
            return 2
    bus = environment.choose()
    if bus is None:
        reason = environment.can_unshare()
        if reason is not None:
            print(environment.missing_message(reason), file=sys.stderr)
            return 2
        return environment.reexec_in_netns(sys.argv[1:] if sys.argv[1:] and sys.argv[1] == "demo"
                                           else ["demo", *sys.argv[1:]])
    if environment.in_private_netns():
        environment.end_with_parent()
        environment.setup_loopback()
    return run_demo(bus, faults, as_json=args.json, keep_running=args.keep_running,
                    settle_s=args.settle_ms / 1e3 if args.settle_ms else None, metrics=args.metrics,
                    plot_dir=args.plot.resolve() if args.plot else None)


def _do_offline(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    kernel = Kernel(model)
    scenarios = scenarios_for(model)
    if args.faults:
        names = {s.name for s in scenarios}
        unknown = [f for f in args.faults if f not in names]
        if unknown:
            print(f"error: unknown fault {', '.join(unknown)}; known faults: {', '.join(sorted(names))}")
            return 2
        scenarios = tuple(s for s in scenarios if s.name in args.faults)
    rows = []
    for scenario in scenarios:
        obs = scenario.observations(model)
        t0 = time.perf_counter()
        result = kernel.diagnose(obs)
        first = result.first()
        top = first.components if result.conflicts else ()
        diagnosis_ms = (time.perf_counter() - t0) * 1e3
        plan = plan_repair(model, top, dict(zip(first.components, first.modes)))
        correct = (scenario.expected is None or tuple(scenario.expected) == top) and (
            scenario.expected_restart is None or scenario.expected_restart == plan.restart)
        rows.append({
            "fault": scenario.name,
            "description": scenario.description,
            "violated": sorted(o for o, s in obs.items() if s == "violated"),
            "expected": list(scenario.expected or ()),
            "diagnosis": list(top),
            "count": result.count,
            "correct": correct,
            "diagnosis_ms": round(diagnosis_ms, 3),
            "restarted": list(plan.restart),
            "stop": list(plan.stop),
            "start": list(plan.start),
            "cannot_restart": list(plan.cannot_restart),
        })
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        _print_table(model.name, rows)
    return 0 if all(r["correct"] for r in rows) else 1


def _print_table(name: str, rows: list[dict]) -> None:
    print(f"candiag offline demo on model {name}: each fault simulated, diagnosed, planned\n")
    for r in rows:
        mark = "ok " if r["correct"] else "BAD"
        print(f"[{mark}] {r['fault']}: {r['description']}")
        print(f"      violated:  {', '.join(r['violated'])}")
        print(f"      diagnosis: {{{', '.join(r['diagnosis'])}}} in {r['diagnosis_ms']:.3f} ms"
              f" (expected {{{', '.join(r['expected'])}}})")
        print(f"      repair:    stop {', '.join(r['stop']) or '-'}; start {', '.join(r['start']) or '-'}"
              + (f"; cannot restart {', '.join(r['cannot_restart'])}" if r["cannot_restart"] else "") + "\n")
    good = sum(r["correct"] for r in rows)
    print(f"{good} of {len(rows)} faults diagnosed and planned as expected")
