"""End to end over vcan0: a robot with the agent, a deadlocked CAN service
diagnosed and repaired over real SocketCAN.

The robot is the smallest that still shows it (tests/socketcan/robot-small.yaml):
the emulated drive and sonar (``candiag emulate`` on socketcan vcan0), the CAN
service that sends their SYNC and RPDO and reads their TPDOs, the MQTT broker the
CAN service takes its fault trigger from, and the agent. The full nine-service
robot of models/robot.yaml, with its event channel, is tested on the host
(tests/test_system_demo.py, tests/test_system_agent.py); in the VM it saturated
both emulated CPUs and needed minutes to come up. The demo's machinery does the
rest (candiag/demo/robot.py, candiag/demo/run.py): wait until every observer is
ok, inject ``deadlock-can``, wait for the agent's "recovered", measure the
timeline with ``measure()``.

Timing: ONE factor, the tier's CANDIAG_TIME_SCALE (the ``timeout`` fixture:
measured at each VM run by tools/vmtest/calibrate.py, 1 on a host with vcan0),
stretches the wait bounds (run_demo's START_TIMEOUT_S and RECOVER_TIMEOUT_S)
and every observer window of the model the agent runs (``scaled_model`` in
conftest.py); the settle, grace and verify times the agent derives from the
windows follow. The robot itself (the CAN service, the emulated nodes) keeps its
real-time periods, so a guest too slow to keep them cannot be helped by any
window: past ROBOT_MAX_FACTOR (the guest's measured slowdown,
CANDIAG_GUEST_FACTOR) this one test is skipped with the factor as the reason.
"""

from __future__ import annotations

import io
import os
import time
from collections import Counter
from pathlib import Path

import psutil
import pytest

from candiag.demo.environment import BusChoice
from candiag.demo.robot import FAULTS_BY_NAME, DemoRobot, wait_for
from candiag.demo.run import RECOVER_TIMEOUT_S, START_TIMEOUT_S, Timeline, measure

from .conftest import GUEST_FACTOR, IN_VM, scaled_model

pytestmark = pytest.mark.socketcan

MODEL = Path(__file__).resolve().parent / "robot-small.yaml"
FAULT = "deadlock-can"
# A deadlocked CAN stops SYNC (and with it the nodes' synchronous TPDOs) and its
# own progress while the nodes' heartbeats go on: the single fault {CAN}, the bus
# exonerated. Nothing in this model depends strongly on CAN: CAN alone restarts.
RESTARTED = ["CAN"]
#: The slowest guest (CANDIAG_GUEST_FACTOR, measured) this robot can be judged
#: on. Measured fault-free (the test prints it): the robot takes 40 % of the
#: guest's two CPUs at 27-36x (a quiet host), 41 % at 88x and 53 % at 72x (other
#: work on the host), 72 % at 97x (one host core kept busy by a busy loop: it
#: passed, the whole test 159 s); the emulated nodes most, then the CAN service,
#: then the agent. Past 150x it would want all of them, and the periods it keeps
#: in real time (SYNC every 50 ms, heartbeats every 100 ms) slip whatever the
#: windows. (With one core busy the factor measured 62-139x in five runs.)
ROBOT_MAX_FACTOR = 150.0
#: How long the fault-free robot's CPU load is measured before the fault.
LOAD_S = 2.0


def _not_ok(robot: DemoRobot) -> list[tuple[str, str, str]]:
    return [(o["id"], o["state"], o["detail"]) for o in robot.agent.report()["observers"]
            if o["state"] != "ok"]


def run_scenario(bus: BusChoice, workdir: Path, scale: float) -> dict:
    """run_demo's flow for one fault; measure()'s row plus what the test reports."""
    out = io.StringIO()
    timeline = Timeline(out)
    began = time.monotonic()
    robot = DemoRobot(bus, workdir, timeline.on_event, path=MODEL,
                      adapt=(lambda model: scaled_model(model, scale)) if scale != 1 else None)
    try:
        robot.start()
        if not wait_for(robot.healthy, START_TIMEOUT_S * scale, 0.1):
            violated = Counter(e["observer"] for e in timeline.events if e["event"] == "violated")
            diagnoses = [(round(e["t"] - began, 1), e.get("components"))
                         for e in timeline.events if e["event"] == "diagnosis"]
            pytest.fail(f"the robot did not come up healthy within {START_TIMEOUT_S * scale:g} s; "
                        f"not ok: {_not_ok(robot)}; violations so far: {violated.most_common()}; "
                        f"diagnoses: {diagnoses}", pytrace=False)
        up_s = time.monotonic() - began
        startup = [e.get("components") for e in timeline.events
                   if e["event"] == "diagnosis" and e.get("components")]
        load, users = cpu_load(LOAD_S)
        t0 = time.monotonic()
        timeline.mark(t0, f"fault injected: {FAULTS_BY_NAME[FAULT].description}")
        robot.inject(FAULT)
        wait_for(lambda: any(e["event"] in ("recovered", "gave up") for e in timeline.since(t0)),
                 RECOVER_TIMEOUT_S * scale, 0.05)
        row = measure(FAULT, FAULTS_BY_NAME[FAULT].expected, t0, timeline.since(t0))
        settle_s = robot.agent.monitor.settle_s
    finally:
        robot.close()
    return {**row, "up_s": round(up_s, 1), "settle_s": settle_s, "startup_diagnoses": startup,
            "load": load, "users": users, "timeline": out.getvalue()}


def _cpu_seconds() -> dict[int, tuple[str, float]]:
    """{pid: (name, CPU seconds)} of this process (the agent's threads run
    here) and its live children."""
    seconds = {}
    for proc in [psutil.Process(), *psutil.Process().children(recursive=True)]:
        try:
            times = proc.cpu_times()
            name = " ".join(proc.cmdline()[-2:]) if proc.pid != os.getpid() else "agent+pytest"
        except psutil.Error:
            continue
        seconds[proc.pid] = (name, times.user + times.system)
    return seconds


def cpu_load(seconds: float) -> tuple[float, str]:
    """The fault-free robot's share of all this machine's CPUs over
    ``seconds``, and its biggest users."""
    c0, t0 = _cpu_seconds(), time.monotonic()
    time.sleep(seconds)
    c1, wall = _cpu_seconds(), (time.monotonic() - t0) * (psutil.cpu_count() or 1)
    used = sorted(((cpu - c0[pid][1], name) for pid, (name, cpu) in c1.items() if pid in c0),
                  reverse=True)
    return (sum(u for u, _ in used) / wall,
            ", ".join(f"{name} {u / wall:.0%}" for u, name in used[:4]))


def _left_over() -> list[str]:
    """Processes this test started that still run (zombies not counted)."""
    left = []
    for proc in psutil.Process().children(recursive=True):
        try:
            if proc.status() != psutil.STATUS_ZOMBIE:
                left.append(" ".join(proc.cmdline()[-3:]))
        except psutil.Error:
            continue
    return left


def test_deadlocked_can_service_is_diagnosed_and_repaired(tmp_path, channel, timeout, capsys):
    if IN_VM and GUEST_FACTOR is not None and GUEST_FACTOR > ROBOT_MAX_FACTOR:
        pytest.skip(f"guest measured {GUEST_FACTOR:g}x slower than the host, past the "
                    f"{ROBOT_MAX_FACTOR:g}x the robot's real-time periods allow")
    scale = timeout(1)
    row = run_scenario(BusChoice("socketcan", channel, channel), tmp_path, scale)
    with capsys.disabled():
        print(f"\nrobot on {channel}: up in {row['up_s']} s (diagnoses on the way up: "
              f"{row['startup_diagnoses'] or 'none'}), settle {row['settle_s']:.2f} s, "
              f"scale {scale:g}, fault-free load {row['load']:.0%} of {psutil.cpu_count()} CPUs "
              f"({row['users']})"
              f"\n{row['timeline']}"
              + " ".join(f"{k}={row[k]}" for k in ("diagnosis", "detect_ms", "diagnosis_ms",
                                                   "recover_ms", "restarted", "repairs")))
    assert row["diagnosis"] == ["CAN"], row["timeline"]
    assert row["correct"], row["timeline"]  # diagnosed as expected and recovered
    assert row["restarted"] == RESTARTED, row["timeline"]
    assert row["repairs"] == 1, row["timeline"]
    # DemoRobot.close() ended everything it started: broker, emulator, services.
    wait_for(lambda: not _left_over(), timeout(5), 0.1)
    assert _left_over() == []
