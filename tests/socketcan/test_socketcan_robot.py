"""End to end over vcan0: the robot of models/robot.yaml with the agent, a
deadlocked CAN service diagnosed and repaired.

The demo's machinery does all of it (candiag/demo/robot.py, candiag/demo/run.py):
DemoRobot starts mosquitto, the emulated drive and sonar (``candiag emulate`` on
socketcan vcan0), the nine services as real processes and the agent; the flow is
run_demo's: wait until every observer is ok, inject ``deadlock-can``, wait for
the agent's "recovered", measure the timeline with ``measure()``.

Timing: ONE factor, the tier's CANDIAG_TIME_SCALE (the ``timeout`` fixture; 20
in the VM, 1 on a host with vcan0), stretches the wait bounds (run_demo's
START_TIMEOUT_S and RECOVER_TIMEOUT_S) and every observer window of the model
the agent runs (``scaled_model`` in conftest.py); the settle, grace and verify
times the agent derives from the windows follow. The robot itself (services,
emulated nodes) keeps its real-time periods. The scaled model goes in through
``DemoRobot(adapt=...)``.

Measured in the VM (2 TCG vCPUs, saturated by the robot): up in about 30 s,
the deadlock diagnosed about 23 s and recovered about 34 s after the fault; the
test takes about 70 s. Unscaled, the guest never comes up healthy.
"""

from __future__ import annotations

import io
import time
from collections import Counter
from pathlib import Path

import psutil
import pytest

from candiag.demo.environment import BusChoice
from candiag.demo.robot import FAULTS_BY_NAME, DemoRobot, wait_for
from candiag.demo.run import RECOVER_TIMEOUT_S, START_TIMEOUT_S, Timeline, measure

from .conftest import scaled_model

pytestmark = pytest.mark.socketcan

FAULT = "deadlock-can"
# The paper: a deadlocked CAN silences Motion and Sonar and is found as the single
# fault; Motion and Sonar strongly depend on CAN (calls CAN_1, CAN_2), BehaviorEngine
# on Motion and Sonar (MotionControl, RangeSensor): all four are restarted.
RESTARTED = ["BehaviorEngine", "CAN", "Motion", "Sonar"]


def _not_ok(robot: DemoRobot) -> list[tuple[str, str, str]]:
    return [(o["id"], o["state"], o["detail"]) for o in robot.agent.report()["observers"]
            if o["state"] != "ok"]


def run_scenario(bus: BusChoice, workdir: Path, scale: float) -> dict:
    """run_demo's flow for one fault; measure()'s row plus what the test reports."""
    out = io.StringIO()
    timeline = Timeline(out)
    began = time.monotonic()
    robot = DemoRobot(bus, workdir, timeline.on_event,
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
        time.sleep(0.5)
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
            "timeline": out.getvalue()}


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
    scale = timeout(1)
    row = run_scenario(BusChoice("socketcan", channel, channel), tmp_path, scale)
    with capsys.disabled():
        print(f"\nrobot on {channel}: up in {row['up_s']} s (diagnoses on the way up: "
              f"{row['startup_diagnoses'] or 'none'}), settle {row['settle_s']:.2f} s, "
              f"scale {scale:g}\n{row['timeline']}"
              + " ".join(f"{k}={row[k]}" for k in ("diagnosis", "detect_ms", "diagnosis_ms",
                                                   "recover_ms", "restarted", "repairs")))
    assert row["diagnosis"] == ["CAN"], row["timeline"]
    assert row["correct"], row["timeline"]  # diagnosed as expected and recovered
    assert row["restarted"] == RESTARTED, row["timeline"]
    assert row["repairs"] == 1, row["timeline"]
    # DemoRobot.close() ended everything it started: broker, emulator, services.
    wait_for(lambda: not _left_over(), timeout(5), 0.1)
    assert _left_over() == []
