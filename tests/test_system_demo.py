"""System tier: ``candiag demo --json`` end to end, as a real subprocess.

The demo starts the emulated robot (CANopen drive and sonar, the paper's
nine services, mosquitto) and the agent, pulls each fault and reports what
the agent diagnosed and restarted. It runs as ``sys.executable -m candiag
demo`` and re-executes itself under ``unshare --net`` as a user's demo does;
around it the test puts a private PID namespace (tests/netns_helper.py) so
that its agent never sees, adopts or stops the robot of another test run on
this machine, and a private ``TMPDIR`` for the demo's control socket and
work folder. The helper reports what the demo left running when it ended;
the test also looks on the host, with psutil, for robot, emulator or broker
processes that carry this run's tag in their environment.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import psutil
import pytest

from tests import netns_helper
from tests.test_plot import svg_content

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.system

_WHY = netns_helper.unavailable()
needs_netns = pytest.mark.skipif(_WHY is not None, reason=_WHY or "")

#: The paper's restart sets (section 5), extended to the bus: a node or the
#: broker alone; CAN takes down its clients Motion and Sonar, and BE as
#: the client of Motion and Sonar.
RESTARTED = {
    "kill-worldmodel": ["WorldModel"],
    "deadlock-motion": ["BehaviorEngine", "Motion"],
    "deadlock-can": ["BehaviorEngine", "CAN", "Motion", "Sonar"],
    "silence-drive": ["drive"],
    "preop-sonar": ["sonar"],
    "emcy-drive": ["drive"],
    "stop-broker": ["mqtt"],
}
ROW_KEYS = {"fault", "expected", "diagnosis", "correct", "detect_ms", "diagnosis_ms",
            "recover_ms", "restarted"}
#: The whole mission takes about 25 s; a slow machine gets much more.
ALL_FAULTS_TIMEOUT_S = 240
FEW_FAULTS_TIMEOUT_S = 120


def _robot_process(proc: psutil.Process) -> bool:
    """A process the demo starts: a robot service, the emulator, the broker."""
    try:
        cmdline = " ".join(proc.cmdline())
        return ("candiag.robot" in cmdline or " emulate " in f" {cmdline} "
                or "mosquitto" in proc.name() or "amqtt" in cmdline)
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return False


def _tagged(tag: str) -> list[str]:
    """The host's robot processes started by this run (tag in their environment)."""
    found = []
    for proc in psutil.process_iter():
        if not _robot_process(proc):
            continue
        try:
            if proc.environ().get("CANDIAG_TEST_TAG") == tag and proc.status() != psutil.STATUS_ZOMBIE:
                found.append(f"{proc.pid} {' '.join(proc.cmdline())}")
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def run_demo(tmp_path: Path, *args: str, timeout: float) -> tuple[subprocess.CompletedProcess, list]:
    """``candiag demo ARGS`` in a private PID namespace; its result and
    the processes it left behind."""
    tag = uuid.uuid4().hex
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    report = tmp_path / "left.json"
    env = {k: v for k, v in os.environ.items() if k != netns_helper.NETNS_ENV}
    env.update(TMPDIR=str(tmpdir), CANDIAG_TEST_TAG=tag, PYTHONUNBUFFERED="1")
    cmd = netns_helper.wrap([sys.executable, "-m", "candiag", "demo", *args], report=report,
                            net=False)
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as exc:  # run() killed unshare: the namespace died with it
        pytest.fail(f"candiag demo {' '.join(args)} still running after {timeout:g} s; "
                    f"stderr:\n{exc.stderr}")
    left = json.loads(report.read_text()) if report.exists() else None
    assert left is not None, f"the helper wrote no report; stderr:\n{proc.stderr}"
    assert _tagged(tag) == [], "robot processes of this run are still running on the host"
    return proc, left


def _rows(proc: subprocess.CompletedProcess) -> list[dict]:
    try:
        rows = json.loads(proc.stdout)
    except json.JSONDecodeError:
        pytest.fail(f"no JSON on stdout (exit {proc.returncode}):\n{proc.stdout}\n"
                    f"stderr:\n{proc.stderr}")
    assert isinstance(rows, list)
    return rows


def _check_row(row: dict) -> list[str]:
    """What is wrong with one fault's row (empty: nothing)."""
    problems = []
    name = row["fault"]
    if not ROW_KEYS <= set(row):
        problems.append(f"{name}: keys missing: {sorted(ROW_KEYS - set(row))}")
    if not row.get("correct"):
        problems.append(f"{name}: not correct: diagnosis {row.get('diagnosis')}, expected "
                        f"{row.get('expected')}, recover_ms {row.get('recover_ms')}")
    if row.get("restarted") != RESTARTED[name]:
        problems.append(f"{name}: restarted {row.get('restarted')}, the paper's "
                        f"{RESTARTED[name]} (repairs: {row.get('repairs')})")
    for key in ("detect_ms", "diagnosis_ms", "recover_ms"):
        if not isinstance(row.get(key), (int, float)):
            problems.append(f"{name}: {key} is {row.get(key)!r}")
    if not problems and not row["detect_ms"] <= row["diagnosis_ms"] <= row["recover_ms"]:
        problems.append(f"{name}: detect {row['detect_ms']} / diagnosis {row['diagnosis_ms']} / "
                        f"recover {row['recover_ms']} ms out of order")
    return problems


@needs_netns
def test_every_fault_diagnosed_and_repaired_as_the_paper_says(tmp_path):
    proc, left = run_demo(tmp_path, "--json", timeout=ALL_FAULTS_TIMEOUT_S)
    rows = _rows(proc)
    assert [r["fault"] for r in rows] == list(RESTARTED)
    problems = [p for row in rows for p in _check_row(row)]
    assert problems == [], "\n".join(problems) + "\n" + json.dumps(rows, indent=1)
    assert proc.returncode == 0, proc.stderr
    assert left == [], f"the demo left processes behind: {left}"


@needs_netns
def test_faults_picks_the_faults_in_the_order_given(tmp_path):
    plots = tmp_path / "plots"
    proc, left = run_demo(tmp_path, "--json", "--faults", "preop-sonar,kill-worldmodel",
                          "--plot", str(plots), timeout=FEW_FAULTS_TIMEOUT_S)
    rows = _rows(proc)
    assert [r["fault"] for r in rows] == ["preop-sonar", "kill-worldmodel"]
    problems = [p for row in rows for p in _check_row(row)]
    assert problems == [], "\n".join(problems)
    assert proc.returncode == 0, proc.stderr
    assert left == [], f"the demo left processes behind: {left}"
    # --plot: a picture of each fault, every observer a row, the fault and diagnosis marked
    for row, observer, node in ((rows[0], "sonar_heartbeat", "sonar"),
                                (rows[1], "worldmodel_alive", "WorldModel")):
        assert row["plot"] == str(plots / f"{row['fault']}.svg")
        texts, ids = svg_content(Path(row["plot"]))
        assert f"fault: {row['fault']}" in texts and f"AB({node})" in texts
        assert "motion_delta" in texts and "can0_state" in texts  # rows of the unaffected too
        assert f"state-{observer}-violated" in ids and "mark-recovered" in ids
        assert any(t.startswith("recovered in ") for t in texts)


def test_an_unknown_fault_exits_2_before_anything_starts(tmp_path):
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "candiag", "demo", "--json", "--faults",
                           "kill-worldmodel,no-such-fault"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.startswith("error: unknown fault no-such-fault; known faults: ")
    for name in RESTARTED:
        assert name in proc.stderr
    assert not list(tmp_path.iterdir()), "the demo made its work folder before refusing"


@needs_netns
@pytest.mark.parametrize("how", ["SIGTERM", "SIGHUP", "SIGKILL"])
def test_the_demo_inside_its_namespace_ends_with_the_outer_process(tmp_path, how):
    """``candiag demo --keep-running`` as a user runs it (it re-executes
    itself under unshare): SIGTERM or SIGHUP to the outer process end the
    demo inside as Ctrl-C does, and so does the outer process's death."""
    env = {k: v for k, v in os.environ.items() if k != netns_helper.NETNS_ENV}
    env.update(TMPDIR=str(tmp_path), PYTHONUNBUFFERED="1")
    out_path = tmp_path / "demo.out"
    with open(out_path, "w") as out:
        outer = subprocess.Popen([sys.executable, "-m", "candiag", "demo", "--faults", "none",
                                  "--keep-running"], cwd=ROOT, env=env, stdout=out,
                                 stderr=subprocess.STDOUT)
    inside: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 90
        while "the robot keeps running" not in out_path.read_text() and outer.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "the robot keeps running" in out_path.read_text(), out_path.read_text()
        inside = psutil.Process(outer.pid).children(recursive=True)
        # unshare, the demo, the broker, the emulator and the nine services at least
        assert len(inside) >= 13, [p.cmdline() for p in inside]
        outer.send_signal(getattr(signal, how))
        outer.wait(timeout=60)
        _gone, alive = psutil.wait_procs(inside, timeout=60)
        assert alive == [], [p.cmdline() for p in alive]
    finally:
        if outer.poll() is None:
            outer.kill()
            outer.wait()
        for proc in inside:  # a failed test leaves nothing behind (unshare's first)
            try:
                proc.kill()
            except psutil.NoSuchProcess:
                pass
    if how != "SIGKILL":
        assert outer.returncode == 130, out_path.read_text()  # as after Ctrl-C
    assert not list(tmp_path.glob("candiag-demo-*")), "the demo did not clean up"
