"""``candiag diagnose MODEL --violated ID[,ID...] [--ok ID[,ID...]] [--json]``:
what would be diagnosed and repaired if these observers failed."""

from __future__ import annotations

import argparse
import json
import sys

from ..diagnosis import DiagnosisResult, Kernel, ObserverState
from ..errors import ObservationError
from ..model import Model, load_model
from ..model.types import PLAIN_MODE
from ..repair import RepairPlan, plan_repair
from ..simulate import FailureMode, observations as simulated
from .args import integer


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "diagnose", help="diagnose offline from observer states",
        description="Diagnose from the given observer states (others are unknown) and plan "
                    "the repair of the top diagnosis. Exit 0 no fault, 1 faults found, "
                    "2 usage or model error.")
    parser.add_argument("model", help="model file (YAML)")
    parser.add_argument("--violated", type=_ids, default=[], metavar="ID[,ID...]",
                        help="observers that report a violation")
    parser.add_argument("--ok", type=_ids, default=[], metavar="ID[,ID...]",
                        help="observers that report ok")
    parser.add_argument("--rest-ok", action="store_true",
                        help="every observer not named in --violated is ok")
    parser.add_argument("--simulate", type=_ids, default=[], metavar="COMP[:MODE][,...]",
                        help="derive the observations from failing components "
                             "(MODE crash, hang or silent; default crash)")
    parser.add_argument("--limit", type=integer(0), default=20,
                        help="diagnoses to list (default 20)")
    parser.add_argument("--all-minimal", type=integer(1), metavar="SIZE",
                        help="also list every subset-minimal diagnosis up to SIZE components")
    parser.add_argument("--json", action="store_true", help="print a JSON object")
    parser.set_defaults(func=_do_diagnose)


def _ids(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def gather_observations(model: Model, args: argparse.Namespace) -> dict[str, ObserverState]:
    both = sorted(set(args.violated) & set(args.ok))
    if both:
        raise ObservationError(f"observer {', '.join(both)} given both --violated and --ok")
    obs: dict[str, ObserverState] = {}
    if args.simulate:
        faults = {}
        for item in args.simulate:
            comp, _, mode = item.partition(":")
            if comp not in model.components:
                raise ObservationError(f"unknown component {comp}; known components: "
                                       f"{', '.join(sorted(model.components))}")
            try:
                faults[comp] = FailureMode(mode or "crash")
            except ValueError:
                raise ObservationError(f"failure mode of {comp}: expected crash, hang or "
                                       f"silent, got {mode!r}") from None
        obs.update({k: ObserverState(v) for k, v in simulated(model, faults).items()})
    if args.rest_ok:
        obs.update({o: ObserverState.OK for o in model.observers})
    obs.update({o: ObserverState.OK for o in args.ok})
    obs.update({o: ObserverState.VIOLATED for o in args.violated})
    return obs


def result_json(result: DiagnosisResult, plan: RepairPlan, limit: int | None) -> dict:
    """The documented ``diagnose --json`` object (without the inputs)."""
    return {
        "fault": result.fault,
        "cardinality": result.cardinality,
        "count": result.count,
        "diagnoses": [{"components": list(d.components), "size": len(d), "log_odds": round(d.log_odds, 6),
                       "modes": dict(zip(d.components, d.modes))}
                      for d in result.diagnoses(limit)] if result.conflicts else [],
        "groups": [[list(cls) for cls in group] for group in result.groups] if result.conflicts else [],
        "conflicts": [{"components": list(c.components), "observers": list(c.observers)}
                      for c in result.conflicts],
        "exonerated": list(result.exonerated),
        "inconsistent": result.inconsistent,
        "unexplained": list(result.unexplained),
        "plan": plan.to_json(),
    }


def _do_diagnose(args: argparse.Namespace) -> int:
    model = load_model(args.model)
    obs = gather_observations(model, args)
    kernel = Kernel(model)
    result = kernel.diagnose(obs)
    first = result.first()
    top = first.components if result.conflicts else ()
    plan = plan_repair(model, top, dict(zip(first.components, first.modes)))
    minimal = kernel.subset_minimal(obs, args.all_minimal) if args.all_minimal else None
    if args.json:
        out = {"model": model.name,
               "violated": sorted(o for o, s in obs.items() if s is ObserverState.VIOLATED),
               "ok": sorted(o for o, s in obs.items() if s is ObserverState.OK),
               **result_json(result, plan, args.limit)}
        if minimal is not None:
            out["subset_minimal"] = [list(d) for d in minimal]
        json.dump(out, sys.stdout, indent=2)
        print()
    else:
        print(render(result, plan, args.limit))
        if minimal is not None:
            print(f"subset-minimal diagnoses up to size {args.all_minimal}: "
                  + "; ".join("{" + ", ".join(d) + "}" for d in minimal))
    return 1 if result.fault else 0


def render(result: DiagnosisResult, plan: RepairPlan, limit: int | None = 20) -> str:
    if not result.fault:
        return "no fault: all services work properly"
    lines = []
    if result.inconsistent:
        lines.append("inconsistent observations: no diagnosis explains "
                     + ", ".join(result.unexplained))
    if result.conflicts:
        shown = result.diagnoses(limit)
        lines.append(f"{result.count} minimal diagnos{'is' if result.count == 1 else 'es'} "
                     f"of size {result.cardinality}:")
        for rank, d in enumerate(shown, 1):
            moded = [f"{c}: {m}" for c, m in zip(d.components, d.modes) if m != PLAIN_MODE]
            lines.append(f"  {rank}. AB({'), AB('.join(d.components)})"
                         + (f"  ({'; '.join(moded)})" if moded else ""))
        if result.count > len(shown):
            lines.append(f"  ... and {result.count - len(shown)} more")
        lines.append("conflicts:")
        for c in result.conflicts:
            lines.append(f"  {{{', '.join(c.components)}}}  from {', '.join(c.observers)}")
        if result.exonerated:
            lines.append(f"exonerated by healthy outputs: {', '.join(result.exonerated)}")
        lines.append(f"repair of {{{', '.join(plan.diagnosis)}}}: {plan.describe()}")
    return "\n".join(lines)
