"""The benchmarks keep running as the code changes (tiny sizes; the figures
themselves are the scripts' business, not the tests')."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from . import netns_helper
from .conftest import ROOT


def test_frames_benchmark_runs():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "frames.py"), "--frames", "3000",
                           "--log-frames", "3000", "--live-s", "0.3", "--buses", "1,2", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert '"replay"' in proc.stdout and '"live"' in proc.stdout and '"replay_logs"' in proc.stdout
    assert '"dbc"' in proc.stdout
    assert [run["buses"] for run in json.loads(proc.stdout)["buses"]] == [1, 2]


def test_learn_benchmark_runs():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learn.py"), "--minutes", "0.5"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "learned in" in proc.stdout and "peak RSS" in proc.stdout
    assert "node2_tpdo1_after_sync" in proc.stdout  # the bounds table, beside robot.yaml's


# -- the fault matrix (benchmarks/faults.py) -----------------------------------------
def _faults_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("faults_benchmark",
                                                  ROOT / "benchmarks" / "faults.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_fault_matrix_may_repair_only_what_a_scenario_broke_and_its_restart_set():
    faults = _faults_module()
    robot_yaml = ROOT / "models" / "robot.yaml"
    assert faults.allowed(robot_yaml, ()) == set()
    assert faults.allowed(robot_yaml, ("Motion",)) == {"Motion", "BehaviorEngine"}  # the paper's
    events = [{"event": "launched", "component": "Motion"},
              {"event": "plan", "restart": ["BehaviorEngine", "Motion"]},
              {"event": "plan", "restart": ["drive"], "dry_run": True},
              {"event": "node reinit", "node": "drive"}]
    assert faults.repairs(events) == ["Motion", "BehaviorEngine", "Motion"]


def test_fault_matrix_finds_every_torn_line_of_an_event_log(tmp_path):
    faults = _faults_module()
    log = tmp_path / "events.jsonl"
    log.write_bytes(b'{"event": "started", "wall": 1}\n{"event": "pl\n[1]\n{"event": "ok"}\n')
    assert faults.torn_lines(log) == [1, 2]
    log.write_bytes(b'{"event": "started", "wall": 1}\n{"event": "stopped"}')  # no last newline
    assert faults.torn_lines(log) == [1]
    log.write_bytes(b'{"event": "started", "wall": 1}\n')
    assert faults.torn_lines(log) == []


def test_fault_matrix_refuses_an_unknown_scenario_with_the_known_ones():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "faults.py"), "--scenarios",
                           "stall-1s,nosuch"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "error: unknown scenario nosuch; known scenarios: stall-1s, stall-3s" in proc.stderr


_NO_NETNS = netns_helper.unavailable()


@pytest.mark.skipif(_NO_NETNS is not None, reason=_NO_NETNS or "")
def test_fault_matrix_runs_two_cheap_scenarios():
    """Junk on every watched MQTT topic, and a safe-state command that does
    not exist: each handled, no wrong repair, no crash."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "faults.py"), "--quick",
                           "--json", "--scenarios", "mqtt-malformed,safe-state-missing"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {row["scenario"]: row for row in map(json.loads, proc.stdout.splitlines())}
    assert set(rows) == {"mqtt-malformed", "safe-state-missing"}
    for row in rows.values():
        counts = (row["tried"], row["handled"], row["wrong_repairs"], row["crashes"])
        assert counts == (1, 1, 0, 0), row
    assert rows["mqtt-malformed"]["trials"][0]["malformed"] > 0  # the junk reached the tap
    assert rows["safe-state-missing"]["trials"][0]["events"]["safe state failed"] == 1


# -- the diagnosis kernel of two trees (benchmarks/diagnosis_compare.py) ---------------
def _compare_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnosis_compare", ROOT / "benchmarks" / "diagnosis_compare.py")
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
