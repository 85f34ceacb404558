"""The repair planner on the paper's four cases and with nodes and a bus."""

from __future__ import annotations

import textwrap

from candiag.model import parse_model
from candiag.repair import Action, plan_repair


def steps(plan):
    return [(s.action.value, s.component) for s in plan.steps]


def test_deadlocked_motion_restarts_behavior_engine_and_motion_only(robot):
    plan = plan_repair(robot, ["Motion"])
    assert steps(plan) == [("stop", "BehaviorEngine"), ("stop", "Motion"),
                           ("start", "Motion"), ("start", "BehaviorEngine")]
    assert plan.restart == ("BehaviorEngine", "Motion")


def test_killed_laser_restarts_behavior_engine_goal_locator_and_laser(robot):
    plan = plan_repair(robot, ["Laser"])
    assert plan.restart == ("BehaviorEngine", "GoalLocator", "Laser")
    assert plan.stop == ("BehaviorEngine", "GoalLocator", "Laser")
    assert plan.start == ("Laser", "GoalLocator", "BehaviorEngine")


def test_killed_worldmodel_restarts_it_alone(robot):
    plan = plan_repair(robot, ["WorldModel"])
    assert steps(plan) == [("stop", "WorldModel"), ("start", "WorldModel")]


def test_deadlocked_can_restarts_its_strong_dependents_in_order(robot):
    plan = plan_repair(robot, ["CAN"])
    assert plan.restart == ("BehaviorEngine", "CAN", "Motion", "Sonar")
    assert plan.stages == (("BehaviorEngine",), ("Motion", "Sonar"), ("CAN",))
    assert plan.stop == ("BehaviorEngine", "Motion", "Sonar", "CAN")
    assert plan.start == tuple(reversed(plan.stop))
    # nobody is stopped while something that strongly depends on it still runs
    stopped: set[str] = set()
    for comp in plan.stop:
        assert set(robot.strong_dependents(comp)) <= stopped | {comp}
        stopped.add(comp)


def test_node_is_reinitialised_and_bus_reopened_in_place():
    model = parse_model(textwrap.dedent("""\
        buses: {can0: {interface: virtual, channel: c}}
        nodes: {drive: {node_id: 2, bus: can0, heartbeat_ms: 100}}
        services:
          CAN: {run: [can]}
          Motion: {run: [motion]}
          Display: {match: display}
        connections:
          tpdo: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
          sync: {type: frame, from: CAN, to: [drive], bus: can0, cob_id: 0x80, inputs: []}
          drive_api: {type: call, from: CAN, to: [Motion, Display]}
        """))
    plan = plan_repair(model, ["can0", "drive", "CAN"])
    # stop: dependents first, then CAN (it sends on the bus), then the bus goes down
    assert plan.stop == ("Motion", "CAN", "can0")
    assert plan.start == ("can0", "CAN", "drive", "Motion")  # the bus first, then by level
    assert [s.action for s in plan.steps if s.component == "drive"] == [Action.REINIT]
    assert plan.cannot_restart == ("Display",) and not plan.complete
    assert "cannot restart Display (observe only)" in plan.describe()
    assert plan.to_json()["start"] == list(plan.start)


def test_empty_diagnosis_plans_nothing(robot):
    plan = plan_repair(robot, [])
    assert plan.steps == () and plan.describe() == "nothing to repair"


def test_a_mode_a_restart_does_not_fix_is_reported_not_restarted():
    model = parse_model(textwrap.dedent("""\
        buses: {can0: {interface: virtual, channel: c}}
        nodes: {drive: {node_id: 2, bus: can0, heartbeat_ms: 100}}
        services: {CAN: {run: [can]}}
        connections:
          tpdo: {type: frame, from: drive, to: [CAN], cob_id: tpdo1}
        """))
    degraded = plan_repair(model, ["can0"], {"can0": "degraded"})
    assert degraded.report == ("can0",) and degraded.restart == () and degraded.steps == ()
    assert not degraded.complete
    assert degraded.describe() == "report can0 (degraded: not fixed by a restart)"
    assert degraded.to_json()["report"] == ["can0"]
    assert degraded.to_json()["modes"] == {"can0": "degraded"}
    # with a node: the node is reinitialised, the bus beside it reported
    both = plan_repair(model, ["can0", "drive"], {"can0": "degraded", "drive": "abnormal"})
    assert both.restart == ("drive",) and both.report == ("can0",)
    assert both.describe() == "reinit drive; report can0 (degraded: not fixed by a restart)"
    # dead (the bus's best mode where none is given) is restarted
    for dead in (plan_repair(model, ["can0"], {"can0": "dead"}), plan_repair(model, ["can0"])):
        assert dead.restart == ("can0",) and dead.report == () and dead.modes == {"can0": "dead"}
        assert [(s.action, s.component) for s in dead.steps] == [
            (Action.STOP, "can0"), (Action.START, "can0")]
