"""The benchmarks keep running as the code changes (tiny sizes; the figures
themselves are the scripts' business, not the tests')."""

from __future__ import annotations

import json
import subprocess
import sys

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
