"""benchmarks/diagnosis_compare.py: the kernel of two trees on the same
problems (each problem's best round, the worst ratio first), and its
refusals (exit 2)."""

from __future__ import annotations

import json
import subprocess
import sys

from .conftest import ROOT


def _compare_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnosis_compare",
                                                  ROOT / "benchmarks" / "diagnosis_compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_takes_each_problems_best_round_and_puts_the_worst_ratio_first():
    cmp = _compare_module()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from diagnosis import percentile

    def e2e(family, seed, k, ms, cardinality=1):
        return {"what": "e2e", "n": 15, "family": family, "seed": seed, "k": k, "ms": ms,
                "faults": ["a"], "cardinality": cardinality}

    before = cmp.best_of([[e2e("tree", 0, 1, 2.0), e2e("fleet", 0, 1, 1.0)],
                          [e2e("tree", 0, 1, 1.0), e2e("fleet", 0, 1, 3.0)]])
    after = cmp.best_of([[e2e("tree", 0, 1, 1.1), e2e("fleet", 0, 1, 2.0, cardinality=2)]])
    families, cells, compiles, differ = cmp.compare(before, after, percentile)
    assert [(r["family"], r["k"], round(r["p50_ratio"], 3)) for r in families] == [("fleet", None, 2.0),
                                                                                 ("tree", None, 1.1)]
    assert [(r["family"], r["k"]) for r in cells] == [("fleet", 1), ("tree", 1)]
    assert compiles == []
    assert differ == ["n=15 family=fleet k=1 seed=0: before faults=['a'] cardinality 1, "
                      "after faults=['a'] cardinality 2"]


def test_compare_runs_a_tree_against_itself(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "diagnosis_compare.py"), str(ROOT),
                           "--sizes", "15", "--families", "tree,canhub", "--seeds", "2", "--rounds", "2",
                           "--repeats", "2", "--limit", "1000", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert {(r["family"], r["k"]) for r in rows if "p50_ratio" in r} == {
        (f, k) for f in ("tree", "canhub") for k in (None, 1, 2, 3, 4, 5)}
    assert {r["family"] for r in rows if "models" in r} == {"tree", "canhub"}
    assert all(r["problems"] == 2 * (5 if r["k"] is None else 1) for r in rows if "p50_ratio" in r)


def test_compare_refuses_a_revision_git_does_not_know():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "diagnosis_compare.py"), "no-such-rev",
                           "--sizes", "15"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "error: git archive no-such-rev:" in proc.stderr


def test_compare_refuses_a_tree_whose_kernel_would_come_from_elsewhere(tmp_path):
    (tmp_path / "candiag").mkdir()
    (tmp_path / "candiag" / "__init__.py").write_text("")  # no kernel: the editable install has one
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "diagnosis_compare.py"), str(tmp_path),
                           "--sizes", "15", "--families", "tree", "--seeds", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"error: imported from outside {tmp_path}: candiag.diagnosis (" in proc.stderr
    assert "error: the worker exited 2 at family=tree n=15 seed=0" in proc.stderr
