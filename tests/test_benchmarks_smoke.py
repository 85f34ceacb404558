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
