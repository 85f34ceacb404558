"""The benchmarks keep running as the code changes (tiny sizes; the figures
themselves are the scripts' business, not the tests')."""

from __future__ import annotations

import json
import os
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


def test_frames_benchmark_runs_the_log_replays_alone():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "frames.py"), "--only", "logs",
                           "--log-frames", "2000", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert list(result) == ["replay_logs"]
    assert [run["format"] for run in result["replay_logs"]] == [".log", ".blf", ".asc"]
    assert all(run["frames"] == 2000 and run["ratio"] > 0 for run in result["replay_logs"])
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "frames.py"), "--only", "logs,nope"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--only logs,nope: expected parts of engine,logs,live,dbc,buses" in bad.stderr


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
_RECEIVE_FLOOD = """\
import json, subprocess, sys
import can
bus = can.Bus(interface="udp_multicast", channel=sys.argv[2])
spec = {"interface": "udp_multicast", "channel": sys.argv[2], "id": 0x7F0, "span": 4, "dlc": 8,
        "rate": 500, "seconds": 0.5}
sender = subprocess.run([sys.executable, sys.argv[1], "--transmit", json.dumps(spec)],
                        capture_output=True, text=True, timeout=60)
frames = []
while (msg := bus.recv(1.0)) is not None:
    frames.append([msg.arbitration_id, msg.dlc, msg.data.hex(), msg.is_extended_id,
                   msg.is_remote_frame, msg.is_error_frame, msg.is_fd])
bus.shutdown()
print(json.dumps({"sent": json.loads(sender.stdout), "frames": frames}))
"""


@pytest.mark.skipif(_NO_NETNS is not None, reason=_NO_NETNS or "")
def test_the_flood_s_prepacked_datagrams_are_frames_to_python_can():
    """The flood's transmitter packs each frame once and sends the datagrams
    itself: python-can's udp_multicast Bus (as the agent reads the bus)
    receives every one as the frame it was, ids in turn."""
    from candiag.demo.environment import MULTICAST_GROUP

    proc = subprocess.run(netns_helper.wrap([sys.executable, "-c", _RECEIVE_FLOOD,
                                             str(ROOT / "benchmarks" / "faults.py"),
                                             MULTICAST_GROUP]),
                          capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={**os.environ, netns_helper.NETNS_ENV: "1"})
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    sent = out["sent"]
    assert sent["errors"] == 0 and 200 <= sent["sent"] <= 251, sent
    assert len(out["frames"]) == sent["sent"]  # 250 datagrams fit the receiver's buffer
    assert out["frames"] == [[0x7F0 + i % 4, 8, "00" * 8, False, False, False, False]
                             for i in range(sent["sent"])]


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


@pytest.mark.skipif(_NO_NETNS is not None, reason=_NO_NETNS or "")
def test_metrics_benchmark_scrapes_the_demos_agent():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "metrics.py"), "--scrapes", "5",
                           "--every-ms", "20", "--idle-s", "0.2", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    runs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [(r["every_ms"], r["scrapes"]) for r in runs] == [(20, 5), (0, 5)]
    for r in runs:  # the scraper checked each answer: status, format, a known sample
        assert r["healthy_at_end"] and r["bytes"]["min"] > 10_000
        assert r["wire_bytes"]["max"] < r["bytes"]["min"]  # gzip'd, as Prometheus asks
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "metrics.py"), "--scrapes", "0"],
                          capture_output=True, text=True, timeout=60)
    assert (proc.returncode, proc.stderr) == (2, "error: --scrapes must be >= 1, --every-ms and "
                                                 "--idle-s > 0\n")


@pytest.mark.skipif(_NO_NETNS is not None, reason=_NO_NETNS or "")
def test_reader_benchmark_runs():
    """benchmarks/reader.py (it runs itself in a private network namespace)."""
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "reader.py"), "--runs", "1",
                           "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.splitlines()[-1])
    assert result["decode"]["drain_us"] > 0 and result["drain"]["read_us_per_frame"] > 0
    assert result["route"]["route_us_per_frame"] > 0
    assert result["loop"]["loop_and_route_us_per_frame"] > result["loop"]["loop_us_per_frame"] > 0


def test_loop_benchmark_runs_a_fault_free_robot():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "loop.py"), "--ticks", "40",
                           "--cold-ticks", "0", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    warm = json.loads(proc.stdout)["warm"]
    assert warm["not_ok"] == [] and warm["events"] == []  # every observer ok, nothing to report
    assert warm["sample_us"] > 0 and warm["core_us"] > 0
