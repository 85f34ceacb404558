"""The diagnosis kernel of two trees side by side, on the same problems.

    .venv/bin/python benchmarks/diagnosis_compare.py BEFORE [--after AFTER]
        [--rounds N] [--repeats N] [--seeds N] [--sizes ...] [--families ...]
        [--max-k K] [--limit 1.10] [--json]

BEFORE and AFTER are git revisions of this repository (extracted with
``git archive`` into a temporary directory) or directories holding a
checkout; AFTER defaults to this checkout as it is on disk. Each tree
builds its own problems with its own ``benchmarks/generators.py`` from the
same seeds (the seeds, the fault draws and the cells of
``benchmarks/diagnosis.py``), so a model the two trees describe
differently (say with and without fault modes) is diagnosed by each the
way that tree would.

One worker process (this script with ``--worker TREE`` for each tree)
imports both trees' kernels and generators, each apart from the other,
and times per problem the kernel end to end as ``diagnosis.py`` does
(``Kernel.diagnose``, ``r.conflicts``, ``r.first()``), and per model
``Kernel(model)`` (the compile step, without freeing the last kernel). The
two trees take turns call by call (before, after, after, before, ...), so
that whatever load the machine has falls on both alike, ``--repeats``
calls each, and that ``--rounds`` times over every model; per problem the
best of all its calls counts. The ratio after/before of the p50 and of
the p99 is printed per (n, family) over every k and seed, then per cell
(n, family, k) over the seeds, the worst first, and per (n, family) the
ratio of the median compile time. The problems' faults and cardinalities are compared
too (they should be the same; a difference is counted, not hidden).

Exit status: 0 every (n, family) ratio (p50, p99, compile) within
``--limit``, 1 some over it (or a problem that differs between the trees),
2 a usage error or a worker that failed. A cell of 10 seeds and one k is
shown, not judged: on a shared machine its p99 is one problem.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from typing import NoReturn

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

#: the cells of diagnosis.py --quick, with more seeds at 10,000
DEFAULT_SEEDS = {15: 10, 100: 10, 1000: 10, 10000: 5}
#: calls per problem in a run (the best counts): many where a call takes
#: microseconds, so that one preemption does not decide
DEFAULT_REPEATS = {15: 25, 100: 25, 1000: 15, 10000: 5}


def _fail(message: str) -> NoReturn:
    print(message, file=sys.stderr)
    raise SystemExit(2)


# -- the worker: both trees in one process, one model at a time -------------

def _ours(name: str) -> bool:
    return name in ("candiag", "generators") or name.startswith("candiag.")


def load_tree(tree: str):
    """``Kernel``, ``generate`` and ``problem`` of ``tree``, imported apart
    from any other tree's: its modules leave ``sys.modules`` again (each
    keeps its own globals, and none of them imports at call time)."""
    sys.path[:0] = [tree, os.path.join(tree, "benchmarks")]
    try:
        kernel = importlib.import_module("candiag.diagnosis.kernel")
        generators = importlib.import_module("generators")
    finally:
        del sys.path[:2]
    loaded = [name for name in sys.modules if _ours(name)]
    inside = os.path.abspath(tree) + os.sep
    elsewhere = sorted(f"{name} ({sys.modules[name].__file__})" for name in loaded
                       if not os.path.abspath(sys.modules[name].__file__ or "").startswith(inside))
    if elsewhere:  # an editable install's finder fills in what the tree lacks
        _fail(f"error: imported from outside {tree}: {', '.join(elsewhere)}")
    for name in loaded:
        del sys.modules[name]
    return kernel.Kernel, generators.generate, generators.problem


def _best_of_turns(calls: list, repeats: int) -> list[tuple[int, object]]:
    """Per call, its best time (ns) over ``repeats`` turns and its last
    result; a call times itself and returns (ns, result). In a turn every
    call runs once, the order turned round each turn."""
    best: list[tuple[int, object] | None] = [None] * len(calls)
    order = list(range(len(calls)))
    for _ in range(repeats):
        for side in order:
            t, result = calls[side]()
            if best[side] is None or t < best[side][0]:
                best[side] = (t, result)
        order.reverse()
    return best  # type: ignore[return-value]


def worker(trees: list[str], max_k: int) -> None:
    """Read ``family n seed repeats`` lines; for each, print per tree
    (``side``: its index) the model's compile time and per problem its
    end-to-end time, faults and cardinality (one JSON object a line), then
    ``{"what": "done"}``. The trees take turns call by call. The last model
    is kept: the next round on it generates nothing."""
    sides = [load_tree(tree) for tree in trees]
    out = sys.stdout
    last: tuple | None = None
    for line in sys.stdin:
        family, n_text, seed_text, repeats_text = line.split()
        n, seed, repeats = int(n_text), int(seed_text), int(repeats_text)
        if last is None or last[0] != (family, n, seed):
            last = models = problems = None  # the last models freed first
            models = [generate(family, n, seed) for _, generate, _ in sides]
            last = ((family, n, seed), models,
                    [[(k, problem(family, n, seed, k, model)) for k in range(1, max_k + 1)]
                     for (_, _, problem), model in zip(sides, models)])
        _, models, problems = last
        gc.collect()
        kernels: list = [None] * len(sides)

        def compile_on(side: int):
            def call():
                kernels[side] = None  # the last one freed before the clock starts, not timed with this one
                t0 = time.perf_counter_ns()
                kernels[side] = sides[side][0](models[side])
                return time.perf_counter_ns() - t0, None
            return call

        compiled = _best_of_turns([compile_on(side) for side in range(len(sides))], repeats)
        for side, (t, _) in enumerate(compiled):
            out.write(json.dumps({"what": "compile", "n": n, "family": family, "seed": seed, "side": side,
                                  "ms": t / 1e6}) + "\n")
        for i in range(max_k):
            found = [problems[side][i][1] for side in range(len(sides))]
            if any(f is None for f in found):
                continue

            def e2e_on(side: int):
                kernel, obs = kernels[side], found[side].observations

                def call():
                    t0 = time.perf_counter_ns()
                    r = kernel.diagnose(obs)
                    r.conflicts
                    r.first()
                    return time.perf_counter_ns() - t0, r
                return call

            timed = _best_of_turns([e2e_on(side) for side in range(len(sides))], repeats)
            for side, (t, r) in enumerate(timed):
                out.write(json.dumps({"what": "e2e", "n": n, "family": family, "seed": seed, "side": side,
                                      "k": i + 1, "ms": t / 1e6, "faults": list(found[side].faults),
                                      "cardinality": r.cardinality}) + "\n")
        out.write('{"what": "done"}\n')
        out.flush()


# -- the trees ------------------------------------------------------------------

def checkout(rev: str, into: str) -> str:
    """A directory with ``rev``'s tree: ``rev`` itself if it is a directory,
    else ``git archive rev`` unpacked under ``into``."""
    if os.path.isdir(rev):
        if not os.path.isdir(os.path.join(rev, "candiag")):
            _fail(f"error: {rev} holds no candiag checkout (no candiag/ in it)")
        return os.path.abspath(rev)
    proc = subprocess.run(["git", "-C", ROOT, "archive", "--format=tar", rev, "candiag", "benchmarks"],
                          capture_output=True)
    if proc.returncode != 0:
        _fail(f"error: git archive {rev}: {proc.stderr.decode(errors='replace').strip()}")
    dest = os.path.join(into, rev.replace("/", "_"))
    with tarfile.open(fileobj=io.BytesIO(proc.stdout)) as tar:
        tar.extractall(dest, filter="data")
    return dest


class Worker:
    """The worker process, on both trees."""

    def __init__(self, trees: tuple[str, ...], max_k: int) -> None:
        self.trees = trees
        self.proc = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), "--max-k", str(max_k)]
            + [arg for tree in trees for arg in ("--worker", tree)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def run(self, family: str, n: int, seed: int, repeats: int) -> list[dict]:
        self.proc.stdin.write(f"{family} {n} {seed} {repeats}\n")
        self.proc.stdin.flush()
        records = []
        for line in self.proc.stdout:
            rec = json.loads(line)
            if rec["what"] == "done":
                return records
            records.append(rec)
        _fail(f"error: the worker exited {self.proc.wait()} at family={family} n={n} seed={seed}")

    def close(self) -> None:
        try:
            self.proc.stdin.close()  # its end of input: the worker returns
        except BrokenPipeError:  # it is gone already
            pass
        self.proc.wait()


# -- the comparison ----------------------------------------------------------------

def best_of(runs: list[list[dict]]) -> dict[tuple, dict]:
    """Per problem (and per model's compile), the record of its best round."""
    best: dict[tuple, dict] = {}
    for records in runs:
        for rec in records:
            key = (rec["what"], rec["n"], rec["family"], rec["seed"], rec.get("k"))
            if key not in best or rec["ms"] < best[key]["ms"]:
                best[key] = rec
    return best


def _ratio_row(n: int, family: str, k: int | None, b: list[float], a: list[float], percentile) -> dict:
    b50, a50, b99, a99 = percentile(b, 0.5), percentile(a, 0.5), percentile(b, 0.99), percentile(a, 0.99)
    return {"n": n, "family": family, "k": k, "problems": len(b),
            "before_p50_ms": b50, "after_p50_ms": a50, "p50_ratio": a50 / b50,
            "before_p99_ms": b99, "after_p99_ms": a99, "p99_ratio": a99 / b99}


def _worst_first(rs: list[dict]) -> list[dict]:
    return sorted(rs, key=lambda r: -max(r["p50_ratio"], r["p99_ratio"]))


def compare(before: dict[tuple, dict], after: dict[tuple, dict],
            percentile) -> tuple[list[dict], list[dict], list[dict], list[str]]:
    """Rows per (n, family) over every k (``k`` None), per cell (n,
    family, k) and per (n, family) compile, and the problems that differ
    between the trees."""
    cells: dict[tuple, tuple[list[float], list[float]]] = {}
    compiles: dict[tuple, tuple[list[float], list[float]]] = {}
    differ: list[str] = []
    for key, b in before.items():
        a = after.get(key)
        if a is None:
            differ.append(f"{key}: only in before")
            continue
        what, n, family, seed, k = key
        if what == "compile":
            pair = compiles.setdefault((n, family), ([], []))
        else:
            pair = cells.setdefault((n, family, k), ([], []))
            if a["faults"] != b["faults"] or a["cardinality"] != b["cardinality"]:
                differ.append(f"n={n} family={family} k={k} seed={seed}: before faults={b['faults']} "
                              f"cardinality {b['cardinality']}, after faults={a['faults']} "
                              f"cardinality {a['cardinality']}")
        pair[0].append(b["ms"])
        pair[1].append(a["ms"])
    differ.extend(f"{key}: only in after" for key in after if key not in before)

    families: dict[tuple, tuple[list[float], list[float]]] = {}
    for (n, family, _k), (b, a) in cells.items():
        pair = families.setdefault((n, family), ([], []))
        pair[0].extend(b)
        pair[1].extend(a)
    family_rows = _worst_first([_ratio_row(n, f, None, b, a, percentile)
                                for (n, f), (b, a) in families.items()])
    cell_rows = _worst_first([_ratio_row(n, f, k, b, a, percentile) for (n, f, k), (b, a) in cells.items()])
    compile_rows = []
    for (n, family), (b, a) in compiles.items():
        b50, a50 = percentile(b, 0.5), percentile(a, 0.5)
        compile_rows.append({"n": n, "family": family, "models": len(b), "before_ms": b50,
                             "after_ms": a50, "ratio": a50 / b50})
    compile_rows.sort(key=lambda r: -r["ratio"])
    return family_rows, cell_rows, compile_rows, differ


def _table(rs: list[dict]) -> list[str]:
    head = (f"{'n':>6} {'family':<10} {'k':>3} {'probs':>5} {'p50_before':>10} {'p50_after':>10} "
            f"{'p50_x':>6} {'p99_before':>10} {'p99_after':>10} {'p99_x':>6}")
    lines = [head, "-" * len(head)]
    for r in rs:
        lines.append(f"{r['n']:>6} {r['family']:<10} {r['k'] if r['k'] is not None else 'all':>3} "
                     f"{r['problems']:>5} {r['before_p50_ms']:>10.4f} {r['after_p50_ms']:>10.4f} "
                     f"{r['p50_ratio']:>6.3f} {r['before_p99_ms']:>10.4f} {r['after_p99_ms']:>10.4f} "
                     f"{r['p99_ratio']:>6.3f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", nargs="?", help="git revision or directory of the tree before")
    ap.add_argument("--after", default=ROOT, help="git revision or directory of the tree after "
                                                  "(default: this checkout, as on disk)")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each tree, interleaved (default 3)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="calls per problem (and per compile) in a run, the best counts "
                         "(default 25 up to 100 components, 15 at 1,000, 5 at 10,000)")
    ap.add_argument("--seeds", type=int, default=None,
                    help="seeds a cell (default 10; 5 at 10,000)")
    ap.add_argument("--sizes", type=str, default=None, help="comma-separated sizes (default 15,100,1000,10000)")
    ap.add_argument("--families", type=str, default=None, help="comma-separated (default all five)")
    ap.add_argument("--max-k", type=int, default=5, help="most simultaneous faults (default 5)")
    ap.add_argument("--limit", type=float, default=1.10, help="the ratio after/before allowed (default 1.10)")
    ap.add_argument("--json", action="store_true", help="one JSON object a line instead of tables")
    ap.add_argument("--worker", metavar="TREE", action="append", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rounds < 1 or any(v is not None and v < 1 for v in (args.repeats, args.seeds)):
        ap.error("--rounds, --repeats and --seeds take a number >= 1")
    try:
        sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else list(DEFAULT_SEEDS)
    except ValueError:
        ap.error(f"--sizes: expected comma-separated integers, got {args.sizes!r}")
    if args.worker is not None:
        worker(args.worker, args.max_k)
        return 0
    if args.before is None:
        ap.error("the tree before (a git revision or a directory) is required")

    sys.path.insert(0, HERE)
    from diagnosis import percentile
    from generators import FAMILIES

    args.families = args.families.split(",") if args.families else list(FAMILIES)
    unknown = [f for f in args.families if f not in FAMILIES]
    if unknown:
        ap.error(f"unknown family {', '.join(unknown)}; known: {', '.join(FAMILIES)}")
    args.seeds_for = lambda n: args.seeds if args.seeds is not None else DEFAULT_SEEDS.get(n, 10)
    args.repeats_for = lambda n: args.repeats if args.repeats is not None else DEFAULT_REPEATS.get(n, 3)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="candiag-compare-") as tmp:
        trees = (checkout(args.before, tmp), checkout(args.after, tmp))
        work = Worker(trees, args.max_k)
        runs: tuple[list, list] = ([], [])
        try:
            for n in sizes:
                t_size = time.perf_counter()
                for family in args.families:
                    for seed in range(args.seeds_for(n)):
                        for _ in range(args.rounds):
                            records = work.run(family, n, seed, args.repeats_for(n))
                            for side in (0, 1):
                                runs[side].append([r for r in records if r["side"] == side])
                log(f"# n={n}: {time.perf_counter() - t_size:.1f} s")
        finally:
            work.close()
    family_rows, cell_rows, compile_rows, differ = compare(best_of(runs[0]), best_of(runs[1]), percentile)
    over = [r for r in family_rows if max(r["p50_ratio"], r["p99_ratio"]) > args.limit]
    over_compile = [r for r in compile_rows if r["ratio"] > args.limit]
    if args.json:
        for r in family_rows + cell_rows + compile_rows:
            print(json.dumps({key: round(v, 4) if isinstance(v, float) else v for key, v in r.items()}))
    else:
        print(f"before {args.before}, after {args.after}; best of {args.rounds} interleaved rounds x "
              f"{', '.join(f'{args.repeats_for(n)} at n={n}' for n in sizes)} calls per problem; "
              f"ratio = after / before, the worst first")
        print()
        print("Per (n, family), every k (ms):")
        print("\n".join(_table(family_rows)))
        print()
        print("Per cell (n, family, k) (ms):")
        print("\n".join(_table(cell_rows)))
        print()
        print("Kernel(model) compile, median over the models (ms), the worst first:")
        for r in compile_rows:
            print(f"{r['n']:>6} {r['family']:<10} {r['models']:>3} models {r['before_ms']:>10.3f} "
                  f"{r['after_ms']:>10.3f} {r['ratio']:>6.3f}")
        print()
        for what, rs in (("(n, family)", family_rows), ("cell", cell_rows)):
            if rs:
                w50 = max(rs, key=lambda r: r["p50_ratio"])
                w99 = max(rs, key=lambda r: r["p99_ratio"])
                print(f"worst {what}: p50 x{w50['p50_ratio']:.3f} (n={w50['n']} {w50['family']}"
                      f"{'' if w50['k'] is None else ' k=%d' % w50['k']}), p99 x{w99['p99_ratio']:.3f} "
                      f"(n={w99['n']} {w99['family']}{'' if w99['k'] is None else ' k=%d' % w99['k']})")
        if compile_rows:
            worst = compile_rows[0]
            print(f"worst compile: x{worst['ratio']:.3f} (n={worst['n']} {worst['family']})")
        print(f"(n, family) over {args.limit:g}x: {len(over)} of {len(family_rows)}; compile over: "
              f"{len(over_compile)} of {len(compile_rows)}; problems that differ: {len(differ)}; "
              f"total {time.perf_counter() - t0:.1f} s")
    for line in differ[:20]:
        log("!!! " + line)
    return 1 if over or over_compile or differ else 0


if __name__ == "__main__":
    sys.exit(main())
