"""Diagnosis benchmark: the candiag kernel against python-sat's RC2 MaxSAT.

    .venv/bin/python benchmarks/diagnosis.py [--quick] [--json] [--seeds N]

Problems (benchmarks/generators.py): four model families (layered DAG,
tree, fleet of robots, CAN hub) at 15, 100, 1,000 and 10,000 components,
1 to 5 simultaneous faults injected with candiag.simulate.observations, 30
seeds a cell (a seed is one model, used for every k, and one fault draw
per k).

Times, per problem (the median of a few repeats, see ``_repeats``):

- ``e2e``: ``Kernel.diagnose(observations)``, then ``r.conflicts`` and
  ``r.first()``. Kernel(model) (compilation) is excluded; its median time
  is reported once per size and family (``compile_ms``).
- ``full``: ``Kernel.diagnose(observations)``, then the full set of
  minimal-cardinality diagnoses: ``r.groups`` and the exact ``r.count``.
- ``peer``: RC2 (python-sat) end to end on the same Horn clauses: the
  model's hard clauses are turned into integer clauses once per model (the
  peer's "compile", excluded like the kernel's); timed is building the
  WCNF from them plus the observation units and the soft clauses ¬AB(c)
  (weight 1), and solving it to the optimum.

Encoding for the peer (variables AB(c), ok(y) per connection, ok(o) per
observer with extras and per component observer):

    AB(p) ∨ AB(via) ∨ ⋁ ¬ok(x), x ∈ I(y)  ∨ ok(y)    every connection y
    ¬AB(c) ∨ ¬ok(y)     c all_outputs_fail, y produced by or carried via c
    ¬AB(c) ∨ ⋁ AB_M(c), ¬AB_M(c) ∨ AB(c)          c with several modes M
    ¬AB_M(c) ∨ ¬ok(y)   M fails every output, y as above
    ¬AB_M(c)            M seen by observers of c, none observed violated
    ¬ok(y) ∨ ⋁ AB(e) ∨ ok(o)                     observer o of y, extras e
    AB(c) ∨ ok(o)                                 component observer o of c
    observations: ok(y) for a satisfied connection observer, ¬ok(y) for a
    violated one without extras, ¬ok(o) for a violated one with extras or
    a violated component observer.

Every problem's kernel cardinality is checked against RC2's optimum (and
len(r.first()) against the cardinality); any mismatch is printed and the
exit status is 1.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import json
import os
import pstats
import sys
import time
from dataclasses import dataclass, field

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pysat.examples.rc2 import RC2  # noqa: E402
from pysat.formula import WCNF  # noqa: E402

from candiag.diagnosis.kernel import Kernel  # noqa: E402
from candiag.model.types import Model  # noqa: E402
from generators import FAMILIES, MAX_FAULTS, SCENARIOS, SIZES, generate, problem  # noqa: E402

#: goals (ms): p50 per size; at 10,000 also p99 and the speedup over RC2
P50_GOAL_MS = {15: 0.05, 100: 0.2, 1000: 2.0, 10000: 20.0}
P99_GOAL_MS = {10000: 60.0}
SPEEDUP_GOAL = {10000: 2.0}
#: seeds of the bus-down scenario at 10,000 components (full run, --quick),
#: unless --seeds is given
BUS_SEEDS_10000 = (5, 1)


# -- the peer: RC2 on the same Horn clauses -----------------------------------

class PeerEncoding:
    """The model's hard clauses as integer clauses, built once per model."""

    def __init__(self, model: Model) -> None:
        comp_ids = list(model.components)
        self.ab = {c: i + 1 for i, c in enumerate(comp_ids)}
        nv = len(comp_ids)
        self.ok: dict[str, int] = {}
        for cid in model.connections:
            nv += 1
            self.ok[cid] = nv
        hard: list[list[int]] = []
        ab, ok = self.ab, self.ok
        # modes: AB(c) -> one of its modes AB_M(c) (a single mode is AB(c)
        # itself); AB_M(c) -> not ok(y) for its direct outputs where M fails
        # them; where M is seen by observers, AB_M(c) only while one of them
        # is observed violated (a unit per observation, in wcnf())
        fail_vars: dict[str, list[int]] = {}
        seen_modes: list[tuple[int, tuple[str, ...]]] = []
        own: dict[str, list[str]] = {}
        for oid, obs in model.observers.items():
            if obs.connection is None and obs.component is not None:
                own.setdefault(obs.component, []).append(oid)
        for cid, comp in model.components.items():
            modes = comp.fault_modes
            if len(modes) == 1:
                mode_vars = [ab[cid]]
            else:
                mode_vars = list(range(nv + 1, nv + 1 + len(modes)))
                nv += len(modes)
                hard.append([-ab[cid]] + mode_vars)
                hard.extend([-v, ab[cid]] for v in mode_vars)
            for v, mode in zip(mode_vars, modes):
                if mode.outputs_fail:
                    fail_vars.setdefault(cid, []).append(v)
                if mode.seen_by:
                    seen_modes.append((v, tuple(
                        o for o in own.get(cid, ()) if model.observers[o].type in mode.seen_by)))
        self.seen_modes = seen_modes
        for conn in model.connections.values():
            clause = [ab[conn.producer]]
            if conn.via is not None:
                clause.append(ab[conn.via])
            clause.extend(-ok[x] for x in conn.inputs)
            clause.append(ok[conn.id])
            hard.append(clause)
            for c in (conn.producer, conn.via):
                if c is not None:
                    for v in fail_vars.get(c, ()):
                        hard.append([-v, -ok[conn.id]])
        #: observer -> (unit literal if ok, unit literal if violated); None: no unit
        self.units: dict[str, tuple[int | None, int]] = {}
        for oid, obs in model.observers.items():
            if obs.connection is not None:
                y = ok[obs.connection]
                if obs.extra:
                    nv += 1
                    hard.append([-y] + [ab[e] for e in obs.extra] + [nv])
                    self.units[oid] = (y, -nv)
                else:
                    self.units[oid] = (y, -y)
            else:
                nv += 1
                hard.append([ab[obs.component], nv])
                self.units[oid] = (None, -nv)
        self.hard = hard
        self.nv = nv
        self.soft = [[-v] for v in self.ab.values()]

    def wcnf(self, observations: dict[str, str]) -> WCNF:
        f = WCNF()
        hard = list(self.hard)
        units = self.units
        for oid, state in observations.items():
            lit = units[oid][0 if state == "ok" else 1] if state != "unknown" else None
            if lit is not None:
                hard.append([lit])
        for v, seen in self.seen_modes:
            if not any(observations.get(o) == "violated" for o in seen):
                hard.append([-v])
        f.hard = hard
        f.soft = [list(c) for c in self.soft]
        f.wght = [1] * len(self.soft)
        f.topw = len(self.soft) + 1
        f.nv = self.nv
        return f

    def solve(self, observations: dict[str, str], solver: str) -> int | None:
        """Minimal cardinality (the optimum cost), None if unsatisfiable."""
        with RC2(self.wcnf(observations), solver=solver) as rc2:
            model = rc2.compute()
            return None if model is None else rc2.cost


# -- measuring ------------------------------------------------------------------

@dataclass
class Cell:
    n: int
    family: str
    k: int
    e2e: list[float] = field(default_factory=list)  # ms per problem
    full: list[float] = field(default_factory=list)
    peer: list[float] = field(default_factory=list)
    conflicts: list[int] = field(default_factory=list)  # number of conflicts per problem
    cone: list[float] = field(default_factory=list)  # mean conflict size per problem
    cardinality: list[int] = field(default_factory=list)
    mismatches: int = 0
    skipped: int = 0


def percentile(values: list[float], q: float) -> float | None:
    """Linear interpolation between closest ranks (numpy's default)."""
    if not values:
        return None
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def _repeats(n: int, quick: bool) -> int:
    if n <= 100:
        return 5 if quick else 9
    if n <= 1000:
        return 3 if quick else 5
    return 1 if quick else 3


def _median_ms(fn, repeats: int, budget_ms: float = 20.0) -> tuple[float, object]:
    """Median of ``repeats`` calls (one call only if it takes over
    ``budget_ms``: slow calls are not noise-dominated)."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        out = fn()
        times.append((time.perf_counter_ns() - t0) / 1e6)
        if times[0] > budget_ms:
            break
    times.sort()
    return times[len(times) // 2], out


def run(sizes, families, seeds_for, max_k: int, quick: bool, solver: str,
        profile: bool, log) -> tuple[dict, dict, list[str]]:
    cells: dict[tuple[int, str, int], Cell] = {}
    compile_ms: dict[tuple[int, str], list[float]] = {}
    mismatch_lines: list[str] = []
    for n in sizes:
        profiler = cProfile.Profile() if profile else None
        reps = _repeats(n, quick)
        t_size = time.perf_counter()
        for family in families:
            for seed in range(seeds_for(n, family)):
                model = generate(family, n, seed)
                kernel = None  # the last model's freed before the clock starts, not timed with this one
                gc.collect()
                t0 = time.perf_counter_ns()
                kernel = Kernel(model)
                compile_ms.setdefault((n, family), []).append((time.perf_counter_ns() - t0) / 1e6)
                peer = PeerEncoding(model)
                for k in range(1, max_k + 1):
                    cell = cells.setdefault((n, family, k), Cell(n, family, k))
                    found = problem(family, n, seed, k, model)
                    if found is None:
                        cell.skipped += 1
                        continue
                    faults, obs = found.faults, found.observations

                    def e2e():
                        r = kernel.diagnose(obs)
                        r.conflicts
                        return r, r.first()

                    def full():
                        r = kernel.diagnose(obs)
                        return r.groups, r.count

                    where = f"n={n} family={family} k={k} seed={seed} faults={list(faults)}"
                    try:
                        t_e2e, (r, first) = _median_ms(e2e, reps)
                        t_full, _ = _median_ms(full, reps)
                    except Exception as exc:  # a kernel bug must not hide the other figures
                        cell.mismatches += 1
                        mismatch_lines.append(f"{where}: kernel raised {type(exc).__name__}: {exc}")
                        continue
                    cell.e2e.append(t_e2e)
                    cell.full.append(t_full)
                    cell.conflicts.append(len(r.conflicts))
                    cell.cone.append(sum(len(c.components) for c in r.conflicts) / max(1, len(r.conflicts)))
                    cell.cardinality.append(r.cardinality)
                    if profiler is not None:
                        profiler.enable()
                        for _ in range(3 if t_e2e < 50 else 1):
                            e2e()
                            full()
                        profiler.disable()
                    if len(first) != r.cardinality:
                        cell.mismatches += 1
                        mismatch_lines.append(
                            f"{where}: first() has {len(first)} components, cardinality {r.cardinality}")
                    t_peer, cost = _median_ms(lambda: peer.solve(obs, solver), max(1, reps // 3))
                    cell.peer.append(t_peer)
                    if cost != r.cardinality:
                        cell.mismatches += 1
                        mismatch_lines.append(
                            f"{where}: kernel cardinality {r.cardinality} (count {r.count}), RC2 optimum {cost}")
        log(f"# n={n}: {time.perf_counter() - t_size:.1f} s")
        if profiler is not None:
            out = io.StringIO()
            stats = pstats.Stats(profiler, stream=out)
            stats.sort_stats("tottime").print_stats(15)
            log(f"# profile of the kernel calls at n={n} (3 x (e2e + full) per problem, 1 x if slow):")
            log(out.getvalue())
    return cells, compile_ms, mismatch_lines


# -- reporting --------------------------------------------------------------------

def _goal(n: int, p50, p99, speedup) -> str:
    fails = []
    if n in P50_GOAL_MS and p50 is not None and p50 > P50_GOAL_MS[n]:
        fails.append(f"p50>{P50_GOAL_MS[n]:g}")
    if n in P99_GOAL_MS and p99 is not None and p99 > P99_GOAL_MS[n]:
        fails.append(f"p99>{P99_GOAL_MS[n]:g}")
    if n in SPEEDUP_GOAL:
        if speedup is None:
            fails.append("no peer")
        elif speedup < SPEEDUP_GOAL[n]:
            fails.append(f"x{speedup:.1f}<{SPEEDUP_GOAL[n]:g}")
    return "pass" if not fails else "FAIL " + ",".join(fails)


def _mean(values):
    return sum(values) / len(values) if values else None


def _row(n: int, family: str, k: int | None, cells: list[Cell], compile_med) -> dict:
    e2e = [t for c in cells for t in c.e2e]
    full = [t for c in cells for t in c.full]
    peer = [t for c in cells for t in c.peer]
    mismatches = sum(c.mismatches for c in cells)
    p50, p99 = percentile(e2e, 0.5), percentile(e2e, 0.99)
    peer50 = percentile(peer, 0.5)
    speedup = peer50 / p50 if (peer50 is not None and p50) else None
    return {
        "n": n, "family": family, "k": k, "problems": len(e2e),
        "p50_ms": p50, "p99_ms": p99,
        "full_p50_ms": percentile(full, 0.5), "full_p99_ms": percentile(full, 0.99),
        "peer_p50_ms": peer50, "peer_p99_ms": percentile(peer, 0.99), "peer_problems": len(peer),
        "speedup": speedup, "mismatches": mismatches, "compile_ms": compile_med,
        "goal": _goal(n, p50, p99, speedup),
        "mean_conflicts": _mean([x for c in cells for x in c.conflicts]),
        "mean_conflict_size": _mean([x for c in cells for x in c.cone]),
        "mean_cardinality": _mean([x for c in cells for x in c.cardinality]),
        "skipped": sum(c.skipped for c in cells),
    }


def rows(cells: dict, compile_ms: dict) -> tuple[list[dict], list[dict], list[dict]]:
    """Rows per cell, per (n, k) over every family ("all") and per (n, k)
    over the families with uniformly drawn faults ("uniform": without the
    bus-down scenario)."""
    per_cell, per_nk, per_nk_uniform = [], [], []
    sizes = sorted({c.n for c in cells.values()})
    ks = sorted({c.k for c in cells.values()})
    for n in sizes:
        compile_all = [t for (m, _f), ts in compile_ms.items() if m == n for t in ts]
        for k in ks:
            group = [c for c in cells.values() if c.n == n and c.k == k]
            per_nk.append(_row(n, "all", k, group, percentile(compile_all, 0.5)))
            uniform = [c for c in group if c.family not in SCENARIOS]
            if uniform and len(uniform) < len(group):
                per_nk_uniform.append(_row(n, "uniform", k, uniform, percentile(compile_all, 0.5)))
            for c in sorted(group, key=lambda c: c.family):
                per_cell.append(_row(n, c.family, k, [c],
                                     percentile(compile_ms.get((n, c.family), []), 0.5)))
    return per_cell, per_nk, per_nk_uniform


def _fmt(v, width: int, digits: int = 3) -> str:
    if v is None:
        return "-".rjust(width)
    return f"{v:{width}.{digits}f}"


def table(title: str, rs: list[dict], with_family: bool) -> str:
    head = (f"{'n':>6} " + (f"{'family':<10} " if with_family else "") +
            f"{'k':>2} {'probs':>5} {'p50_ms':>9} {'p99_ms':>9} {'full_p50_ms':>11} {'full_p99_ms':>11} "
            f"{'peer_p50_ms':>11} {'peer_p99_ms':>11} {'speedup':>7} {'mism':>4} {'card':>4} {'confl':>5} "
            f"{'csize':>6}  goal")
    lines = [title, head, "-" * len(head)]
    for r in rs:
        lines.append(
            f"{r['n']:>6} " + (f"{r['family']:<10} " if with_family else "") +
            f"{r['k']:>2} {r['problems']:>5} {_fmt(r['p50_ms'], 9)} {_fmt(r['p99_ms'], 9)} "
            f"{_fmt(r['full_p50_ms'], 11)} {_fmt(r['full_p99_ms'], 11)} {_fmt(r['peer_p50_ms'], 11)} "
            f"{_fmt(r['peer_p99_ms'], 11)} {_fmt(r['speedup'], 7, 2)} {r['mismatches']:>4} "
            f"{_fmt(r['mean_cardinality'], 4, 1)} {_fmt(r['mean_conflicts'], 5, 1)} "
            f"{_fmt(r['mean_conflict_size'], 6, 1)}  {r['goal']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="reduced set: 10 seeds (3 at 10,000, 1 for canhub_bus), fewer repeats")
    ap.add_argument("--json", action="store_true", help="one JSON object a line instead of tables")
    ap.add_argument("--seeds", type=int, default=None,
                    help="seeds a cell, at every size (default 30, but 5 for canhub_bus at 10,000; --quick 10)")
    ap.add_argument("--sizes", type=str, default=None, help="comma-separated sizes (default 15,100,1000,10000)")
    ap.add_argument("--families", type=str, default=None, help=f"comma-separated ({','.join(FAMILIES)})")
    ap.add_argument("--max-k", type=int, default=MAX_FAULTS, help="most simultaneous faults (default 5)")
    ap.add_argument("--solver", default="g3", help="SAT solver under RC2 (default g3, RC2's default)")
    ap.add_argument("--profile", action="store_true",
                    help="cProfile the kernel calls and print the top functions per size (stderr)")
    args = ap.parse_args(argv)

    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else list(SIZES)
    families = args.families.split(",") if args.families else list(FAMILIES)
    base = args.seeds if args.seeds is not None else (10 if args.quick else 30)

    def seeds_for(n: int, family: str) -> int:
        if args.seeds is not None:
            return base
        if n < 10000:
            return base
        if family in SCENARIOS:  # a dead bus at 10,000 takes seconds with the current kernel
            return BUS_SEEDS_10000[1] if args.quick else BUS_SEEDS_10000[0]
        return 3 if args.quick else base

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    cells, compile_ms, mismatch_lines = run(sizes, families, seeds_for, args.max_k,
                                            args.quick, args.solver, args.profile, log)
    per_cell, per_nk, per_nk_uniform = rows(cells, compile_ms)
    total_mismatches = sum(c.mismatches for c in cells.values())
    if args.json:
        for r in per_nk + per_nk_uniform + per_cell:
            print(json.dumps({key: round(v, 4) if isinstance(v, float) else v for key, v in r.items()}))
    else:
        print(table("End to end per (n, k), all families (ms; speedup = peer_p50 / p50; card: mean "
                    "cardinality, confl: mean conflicts, csize: mean conflict size):", per_nk, False))
        print()
        if per_nk_uniform:
            print(table("Per (n, k) without the bus-down scenario (faults drawn uniformly):",
                        per_nk_uniform, False))
            print()
        print(table("Per cell (n, family, k):", per_cell, True))
        print()
        print("Kernel(model) compile time, median per size and family (ms):")
        for n in sorted({n for n, _ in compile_ms}):
            parts = [f"{f} {percentile(compile_ms[(n, f)], 0.5):.2f}" for f in families if (n, f) in compile_ms]
            print(f"  n={n:>6}: " + ", ".join(parts))
        skipped = sum(c.skipped for c in cells.values())
        if skipped:
            print(f"skipped problems (no fault draw violated an observer): {skipped}")
        print(f"total {time.perf_counter() - t0:.1f} s; mismatches: {total_mismatches}")
    if mismatch_lines:
        log(f"!!! {len(mismatch_lines)} MISMATCHES between the kernel and RC2 / first():")
        for line in mismatch_lines:
            log("!!! " + line)
    return 1 if total_mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
