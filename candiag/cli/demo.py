"""``candiag demo [MODEL] [--offline] [--json]``: the paper's scenarios on a
model. This is the offline demo: each fault is simulated over the model,
diagnosed and planned, and the table compares with what the paper reports.
(The live demo on the emulated robot replaces it as the default once the
agent exists; ``--offline`` keeps this one.)"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..diagnosis import Kernel
from ..model import load_model
from ..repair import plan_repair
from ..scenarios import scenarios_for

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "robot.yaml"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("demo", help="run the paper's fault scenarios on a model")
    parser.add_argument("model", nargs="?", default=str(DEFAULT_MODEL),
                        help="model file (default: the paper's robot, models/robot.yaml)")
    parser.add_argument("--offline", action="store_true",
                        help="simulate, diagnose and plan without a robot (the default for now)")
    parser.add_argument("--faults", type=lambda s: [x for x in s.split(",") if x],
                        help="only these scenarios (comma separated)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=_do_demo)


def _do_demo(args: argparse.Namespace) -> int:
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
        top = result.first().components if result.conflicts else ()
        diagnosis_ms = (time.perf_counter() - t0) * 1e3
        plan = plan_repair(model, top)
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
