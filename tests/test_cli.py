"""The offline commands: exit codes and JSON contracts."""

from __future__ import annotations

import json
import subprocess
import sys

from candiag.cli import main

from .conftest import MODELS, ROOT

ROBOT = str(MODELS / "robot.yaml")
BROKEN = str(ROOT / "tests" / "models" / "broken.yaml")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_model_check_good_and_broken(capsys):
    code, out, _ = run(capsys, "model", "check", ROBOT)
    assert code == 0 and out == f"{ROBOT}: ok (13 components, 17 connections, 32 observers)\n"
    code, out, err = run(capsys, "model", "check", BROKEN)
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert lines[0].startswith(f"{BROKEN}:2:1: colour: expected one of the keys")
    assert lines[-1] == "error: broken model (29 problems)"


def test_model_show_json_contract(capsys):
    code, out, _ = run(capsys, "model", "show", ROBOT, "--json")
    assert code == 0
    doc = json.loads(out)
    comps = {c["id"]: c for c in doc["components"]}
    assert comps["BehaviorEngine"]["kind"] == "service"
    assert comps["BehaviorEngine"]["depends_strong"] == ["GoalLocator", "Motion", "Sonar"]
    assert "WorldModel" in comps["BehaviorEngine"]["depends_weak"]
    assert comps["drive"]["kind"] == "canopen_node"
    observers = {o["id"]: o for o in doc["observers"]}
    assert observers["motion_delta"] == {**observers["motion_delta"], "type": "periodic_event",
                                         "producer": "Motion"}
    assert observers["drive_heartbeat"]["producer"] == "drive"
    assert observers["motion_threads"]["producer"] == "Motion"


def test_model_show_text_and_dot(capsys):
    code, out, _ = run(capsys, "model", "show", ROBOT)
    assert code == 0 and "motion_delta" in out and "strong: CAN" in out
    code, out, _ = run(capsys, "model", "show", ROBOT, "--dot")
    assert code == 0 and out.startswith('digraph "robot" {')
    assert '"BehaviorEngine" -> "Motion" [style=solid, label="MotionControl"];' in out
    assert '"Motion" -> "WorldModel" [style=dashed, label="MotionDelta"];' in out


def test_diagnose_json_contract_and_exit_codes(capsys):
    code, out, _ = run(capsys, "diagnose", ROBOT, "--violated", "motion_delta,range_sensor_calls",
                       "--ok", "drive_heartbeat,object_measurement,drive_tpdo1,sonar_tpdo1", "--json")
    assert code == 1
    doc = json.loads(out)
    assert doc["diagnoses"][0]["components"] == ["CAN"]
    assert doc["count"] == 1
    assert {tuple(c["components"]) for c in doc["conflicts"]} == {
        ("CAN", "Motion"), ("BehaviorEngine", "CAN", "Sonar")}
    assert doc["plan"]["restart"] == ["BehaviorEngine", "CAN", "Motion", "Sonar"]
    assert doc["plan"]["stop"] == ["BehaviorEngine", "Motion", "Sonar", "CAN"]
    assert doc["plan"]["start"] == ["CAN", "Sonar", "Motion", "BehaviorEngine"]


def test_diagnose_without_violations_is_healthy(capsys):
    code, out, _ = run(capsys, "diagnose", ROBOT, "--ok", "motion_delta")
    assert code == 0 and out.strip() == "no fault: all services work properly"
    code, out, _ = run(capsys, "diagnose", ROBOT, "--json")
    doc = json.loads(out)
    assert code == 0 and doc["diagnoses"] == [] and doc["plan"]["restart"] == []


def test_diagnose_unknown_observer_exits_2_listing_known(capsys):
    code, out, err = run(capsys, "diagnose", ROBOT, "--violated", "warp_core")
    assert code == 2 and out == ""
    assert err.startswith("error: unknown observer warp_core; known observers: behavior, "
                          "behavior_alive, can0_state,")


def test_diagnose_simulate_and_subset_minimal(capsys):
    code, out, _ = run(capsys, "diagnose", ROBOT, "--simulate", "Motion:hang", "--json",
                       "--all-minimal", "2")
    doc = json.loads(out)
    assert code == 1 and doc["diagnoses"][0]["components"] == ["Motion"]
    assert doc["plan"]["stop"] == ["BehaviorEngine", "Motion"]
    assert ["Motion"] in doc["subset_minimal"]
    code, _, err = run(capsys, "diagnose", ROBOT, "--simulate", "Warp")
    assert code == 2 and "unknown component Warp" in err


def test_usage_error_exits_2(capsys):
    try:
        main(["diagnose"])
    except SystemExit as exc:
        assert exc.code == 2
    else:  # pragma: no cover
        raise AssertionError("no usage error")


def test_offline_demo_all_paper_cases_correct(capsys):
    code, out, _ = run(capsys, "demo", "--offline", "--json")
    rows = json.loads(out)
    assert code == 0
    by = {r["fault"]: r for r in rows}
    assert by["deadlock-motion"]["restarted"] == ["BehaviorEngine", "Motion"]
    assert by["kill-worldmodel"]["restarted"] == ["WorldModel"]
    assert by["deadlock-can"]["diagnosis"] == ["CAN"]
    assert all(r["correct"] for r in rows) and len(rows) == 9


def test_console_entry_point_runs():
    proc = subprocess.run([sys.executable, "-m", "candiag", "model", "check", ROBOT],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "ok (13 components" in proc.stdout


def test_model_import_and_export_round_trip(capsys, tmp_path):
    out_yaml = tmp_path / "motion.yaml"
    code, _, _ = run(capsys, "model", "import", str(MODELS / "paper-table1.xml"), "-o", str(out_yaml))
    assert code == 0
    code, out, _ = run(capsys, "model", "show", str(out_yaml), "--json")
    doc = json.loads(out)
    motion = next(c for c in doc["components"] if c["id"] == "MotionService")
    assert motion["depends_strong"] == ["CanService"]
    assert {(o["type"], o["producer"]) for o in doc["observers"]} == {
        ("threads", "MotionService"), ("periodic_event", "MotionService")}
    code, xml_out, _ = run(capsys, "model", "export", str(out_yaml))
    assert code == 0 and 'class="SPAWNS-PROCESS-RULE"' in xml_out
    assert '<property name="max-sleep-time">150</property>' in xml_out


def test_model_import_broken_xml_exits_2(capsys, tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<model><component id='A'>\n")
    code, out, err = run(capsys, "model", "import", str(bad))
    assert code == 2 and out == "" and err.startswith(f"{bad}:")
