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
    assert comps["can0"]["modes"] == [
        {"name": "dead", "prior": 0.01, "outputs": "fail", "seen_by": [], "restart": True},
        {"name": "degraded", "prior": 0.005, "outputs": "free", "seen_by": ["bus_state"], "restart": False}]
    assert [m["name"] for m in comps["Motion"]["modes"]] == ["abnormal"]
    observers = {o["id"]: o for o in doc["observers"]}
    assert observers["motion_delta"] == {**observers["motion_delta"], "type": "periodic_event",
                                         "producer": "Motion"}
    assert observers["drive_heartbeat"]["producer"] == "drive"
    assert observers["motion_threads"]["producer"] == "Motion"


def test_diagnose_names_a_degraded_bus_and_reports_it(capsys):
    code, out, _ = run(capsys, "diagnose", ROBOT, "--violated", "can0_state", "--rest-ok")
    assert code == 1
    assert "  1. AB(can0)  (can0: degraded)" in out.splitlines(), out
    assert "report can0 (degraded: not fixed by a restart)" in out
    code, out, _ = run(capsys, "diagnose", ROBOT, "--violated", "can0_state", "--rest-ok", "--json")
    doc = json.loads(out)
    assert doc["diagnoses"][0]["components"] == ["can0"] and doc["diagnoses"][0]["modes"] == {"can0": "degraded"}
    assert doc["plan"]["report"] == ["can0"] and doc["plan"]["restart"] == [] and not doc["plan"]["complete"]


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


def test_diagnose_usage_errors_exit_2(capsys):
    for argv in (["--limit", "-1"], ["--limit", "x"], ["--all-minimal", "0"]):
        try:
            main(["diagnose", ROBOT, *argv])
        except SystemExit as exc:
            assert exc.code == 2, argv
        else:  # pragma: no cover
            raise AssertionError(f"no usage error for {argv}")
        assert "error: argument --" in capsys.readouterr().err
    code, out, err = run(capsys, "diagnose", ROBOT, "--violated", "motion_delta,drive_heartbeat",
                         "--ok", "drive_heartbeat")
    assert code == 2 and out == ""
    assert err == "error: observer drive_heartbeat given both --violated and --ok\n"


def test_diagnose_inconsistent_observations_count_no_diagnosis(capsys, tmp_path):
    model = tmp_path / "m.yaml"
    model.write_text(
        "services:\n  A: {run: [sh], fault_mode: all_outputs_fail}\n  B: {run: [sh]}\n"
        "connections:\n  x: {type: event, from: A, to: [B]}\n  y: {type: event, from: A, to: [B]}\n"
        "observers:\n  ox: {type: periodic_event, event: x, max_gap_ms: 10}\n"
        "  oy: {type: periodic_event, event: y, max_gap_ms: 10}\n")
    code, out, _ = run(capsys, "diagnose", str(model), "--ok", "ox", "--violated", "oy", "--json")
    doc = json.loads(out)
    assert code == 1 and doc["inconsistent"] and doc["unexplained"] == ["oy"]
    assert (doc["count"], doc["cardinality"], doc["diagnoses"], doc["groups"]) == (0, 0, [], [])
    code, out, _ = run(capsys, "diagnose", str(model), "--ok", "ox", "--json")
    doc = json.loads(out)
    assert code == 0 and (doc["count"], doc["inconsistent"]) == (1, False)


def test_model_check_prints_warnings_and_still_passes(capsys, tmp_path):
    model = tmp_path / "m.yaml"
    model.write_text("services:\n  A: {run: [no-such-motiond-xyz]}\n")
    code, out, err = run(capsys, "model", "check", str(model))
    assert code == 0
    assert out == f"{model}: ok (1 components, 0 connections, 0 observers, 1 warning)\n"
    assert err == (f"{model}:2:13: warning: services.A.run[0]: expected an executable program, "
                   "absolute or on PATH, got 'no-such-motiond-xyz'\n")


def test_hostile_model_files_exit_2_with_one_positioned_line(capsys, tmp_path):
    bomb = tmp_path / "bomb.yaml"
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 7)]
    bomb.write_text("\n".join(lines) + "\n")
    deep = tmp_path / "deep.yaml"
    deep.write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"# 20 \xb0C\nname: x\n")
    for path, where in ((bomb, "5:5"), (deep, "1:35"), (latin, "1:6")):
        for command in (["model", "check"], ["diagnose"], ["model", "show", "--json"]):
            argv = [*command[:2], str(path), *command[2:]] if command[0] == "model" else [*command, str(path)]
            code, out, err = run(capsys, *argv)
            assert code == 2 and out == "", argv
            first, last = err.splitlines()
            assert first.startswith(f"{path}:{where}: document: expected ") and ", got " in first
            assert last == "error: broken model (1 problem)"


def test_unexpected_error_exits_2_with_one_line(capsys, tmp_path):
    target = tmp_path / "no-such-dir" / "out.yaml"
    code, out, err = run(capsys, "model", "import", str(MODELS / "paper-table1.xml"), "-o", str(target))
    assert code == 2 and out == ""
    assert err == (f"error: unexpected FileNotFoundError: [Errno 2] No such file or directory: "
                   f"'{target}' in candiag model (--debug shows the traceback)\n")
    code, _, err = run(capsys, "--debug", "model", "import", str(MODELS / "paper-table1.xml"),
                       "-o", str(target))
    assert code == 2
    assert err.startswith("Traceback (most recent call last):")
    assert err.endswith(f"error: unexpected FileNotFoundError: [Errno 2] No such file or directory: "
                        f"'{target}' in candiag model\n")


def test_times_on_the_command_line_are_finite_and_positive(capsys):
    for argv in (["check", ROBOT, "--duration", "nan"], ["check", ROBOT, "--duration", "-1"],
                 ["run", ROBOT, "--settle-ms", "inf"], ["demo", "--settle-ms", "0"],
                 ["replay", ROBOT, "some.log", "--settle-ms", "nan"]):
        try:
            main(argv)
        except SystemExit as exc:
            assert exc.code == 2, argv
        else:  # pragma: no cover
            raise AssertionError(f"no usage error for {argv}")
        assert "expected a finite number > 0, got " in capsys.readouterr().err
