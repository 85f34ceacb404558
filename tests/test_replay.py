"""candiag replay: a recorded bus log through the bus-level observers."""

from __future__ import annotations

import json

import can

from candiag.cli import main
from candiag.replay import ReplayEngine, read_log, replay

from .conftest import MODELS

ROBOT = str(MODELS / "robot.yaml")


def robot_bus(t0=1000.0, seconds=4.0, drive_until=None, sonar_until=None):
    """Frames of the robot's bus: SYNC every 20 ms, both TPDO1s after it,
    heartbeats every 100 ms; a node falls silent at its `until`."""
    out = []
    steps = int(seconds / 0.01)
    for i in range(steps):
        t = t0 + i * 0.01
        def alive(until):
            return until is None or t < t0 + until
        if i % 2 == 0:
            out.append(can.Message(timestamp=t, arbitration_id=0x080, dlc=0, is_extended_id=False))
            if alive(drive_until):
                out.append(can.Message(timestamp=t + 0.002, arbitration_id=0x182, data=bytes(8),
                                       is_extended_id=False))
            if alive(sonar_until):
                out.append(can.Message(timestamp=t + 0.003, arbitration_id=0x183, data=bytes(8),
                                       is_extended_id=False))
        if i % 10 == 0:
            if alive(drive_until):
                out.append(can.Message(timestamp=t + 0.004, arbitration_id=0x702, data=b"\x05",
                                       is_extended_id=False))
            if alive(sonar_until):
                out.append(can.Message(timestamp=t + 0.005, arbitration_id=0x703, data=b"\x05",
                                       is_extended_id=False))
    return out


def write_log(path, messages):
    with can.Logger(str(path)) as logger:
        for msg in messages:
            logger.on_message_received(msg)


def test_silent_drive_in_a_candump_log(tmp_path, robot, capsys):
    log = tmp_path / "match.log"
    write_log(log, robot_bus(drive_until=2.0))
    timeline, engine, error = replay(robot, read_log(str(log)))
    assert error is None and engine.frames > 0
    violated = [(e.observer, round(e.t, 2)) for e in timeline if e.event == "violated"]
    assert ("drive_heartbeat", 2.2) in [(o, round(t, 1)) for o, t in violated]
    diagnoses = [e for e in timeline if e.event == "diagnosis"]
    assert diagnoses[-1].components == ("drive",)
    # software observers have no data in a bus log: never violated
    software = {"motion_delta", "world_state", "motion_alive", "motion_threads"}
    assert not software & {e.observer for e in timeline}
    code = main(["replay", ROBOT, str(log), "--json"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert code == 1
    assert {"t", "event"} <= set(lines[0])
    diagnoses = [line for line in lines if line["event"] == "diagnosis"]
    assert diagnoses[-1]["components"] == ["drive"]
    assert lines[-1]["event"] == "summary"  # the last line since the summary came


def test_every_python_can_log_format_replays_the_same(tmp_path, robot):
    frames = robot_bus(drive_until=1.5, seconds=3.0)
    results = {}
    for name in ("bus.log", "bus.asc", "bus.blf", "bus.csv", "bus.trc"):
        path = tmp_path / name
        write_log(path, frames)
        timeline, engine, error = replay(robot, read_log(str(path)))
        assert error is None, (name, error)
        results[name] = [e.components for e in timeline if e.event == "diagnosis"][-1]
    assert set(results.values()) == {("drive",)}, results


def test_a_healthy_log_diagnoses_nothing(tmp_path, robot, capsys):
    log = tmp_path / "ok.log"
    write_log(log, robot_bus())
    assert main(["replay", ROBOT, str(log)]) == 0
    out = capsys.readouterr().out
    assert "diagnosis" not in out and "frames over" in out


def test_a_corrupt_line_is_skipped_counted_and_the_rest_judged(tmp_path, robot, capsys):
    log = tmp_path / "broken.log"
    write_log(log, robot_bus(sonar_until=2.5, seconds=4.0))
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:500] + ["(1002.5) can0 XYZ#zz"] + lines[500:]) + "\n")
    code = main(["replay", ROBOT, str(log)])
    captured = capsys.readouterr()
    assert "skipped 1 unreadable line(s) of 591: line 501: expected a CAN id of 3 or 8 hex digits, got 'XYZ'" in captured.out
    assert "AB(sonar)" in captured.out  # the fault at 2.5 s was after the bad line
    assert code == 1
    empty = tmp_path / "garbage.log"
    empty.write_text("not a log at all\n")
    assert main(["replay", ROBOT, str(empty)]) == 2
    assert "no frame was read" in capsys.readouterr().out


def test_the_engine_keeps_time_monotonic_and_settles(robot):
    engine = ReplayEngine(robot, settle_s=0.3)
    frames = robot_bus(sonar_until=1.0, seconds=2.5)
    frames.insert(50, can.Message(timestamp=frames[40].timestamp - 0.5, arbitration_id=0x080,
                                  dlc=0, is_extended_id=False))  # out of order
    for msg in frames:
        engine.feed(msg)
    timeline = engine.finish()
    assert all(a.t <= b.t for a, b in zip(timeline, timeline[1:]))
    diagnosis = [e for e in timeline if e.event == "diagnosis"][-1]
    assert diagnosis.components == ("sonar",)
    last_change = max(e.t for e in timeline if e.event in ("violated", "ok", "unknown"))
    assert abs(diagnosis.t - (last_change + 0.3)) < 0.02  # the settle time after the last change
