"""The health report (pure): healthy means every observer seen ok; an
observer still unknown (start-up, a reset) is named and is not health."""

from __future__ import annotations

from candiag.model.types import ObserverState
from candiag.monitor import Monitor
from candiag.observers import build_observers
from candiag.observers.base import ObserverLogic
from candiag.report import build_report, render_report

OK, VIOLATED, UNKNOWN = ObserverState.OK, ObserverState.VIOLATED, ObserverState.UNKNOWN


class Scripted(ObserverLogic):
    """An observer whose state the test sets."""

    def __init__(self, spec, wanted=OK):
        super().__init__(spec)
        self.wanted = wanted

    def evaluate(self, now):
        return self.wanted, "scripted", now


def test_a_robot_just_started_is_not_healthy_and_says_what_is_unknown(robot):
    logics = build_observers(robot)
    monitor = Monitor(robot, 1.0, logics)
    monitor.reset(0.0)
    monitor.tick(0.01)
    report = build_report(robot, logics, 0.01)
    assert report["healthy"] is False and report["violated"] == []
    # all but the EMCY observers (ok from the start: no emergency since the reset)
    assert report["unknown"] == [o for o, spec in robot.observers.items()
                                 if spec.type.value != "emcy"]
    assert len(report["unknown"]) > 20
    text = render_report(report)
    assert text.splitlines()[0].startswith(
        "candiag: model robot: NOT HEALTHY: unknown (" + ", ".join(list(robot.observers)[:2]))


def test_healthy_once_every_observer_is_ok_and_not_while_one_is_unknown(robot):
    logics = {oid: Scripted(spec) for oid, spec in robot.observers.items()}
    monitor = Monitor(robot, 1.0, logics)
    monitor.tick(1.0)
    report = build_report(robot, logics, 1.0)
    assert (report["healthy"], report["violated"], report["unknown"]) == (True, [], [])
    assert render_report(report).splitlines()[0] == "candiag: model robot: healthy"

    logics["world_state"].wanted = UNKNOWN
    monitor.tick(2.0)
    report = build_report(robot, logics, 2.0)
    assert (report["healthy"], report["violated"], report["unknown"]) == \
        (False, [], ["world_state"])
    assert render_report(report).splitlines()[0] == \
        "candiag: model robot: NOT HEALTHY: unknown (world_state)"

    logics["motion_delta"].wanted = VIOLATED
    monitor.tick(3.0)
    report = build_report(robot, logics, 3.0)
    assert (report["healthy"], report["violated"], report["unknown"]) == \
        (False, ["motion_delta"], ["world_state"])
    assert render_report(report).splitlines()[0] == "candiag: model robot: FAULTS (motion_delta)"


def test_the_controller_states_passed_through_are_in_the_report_and_its_text(robot):
    from candiag.observers.busstate import decode_error_frame

    logics = build_observers(robot)
    monitor = Monitor(robot, 1.0, logics)
    monitor.reset(0.0)
    state = logics["can0_state"]
    state.frame(0.1)
    # error-passive with its counters (CAN_ERR_CRTL | CAN_ERR_CNT), bus-off, restarted
    state.error_frame(0.2, decode_error_frame(0x204, bytes([0, 0x20, 0, 0, 0, 0, 130, 4])))
    state.error_frame(0.3, decode_error_frame(0x040, bytes(8)))
    monitor.tick(0.3)
    bus = build_report(robot, logics, 0.3)["buses"][0]
    assert (bus["controller"], bus["tec"], bus["rec"]) == ("bus-off", 130, 4)
    assert bus["state"] == "violated" and bus["detail"] == "bus-off"
    state.error_frame(0.5, decode_error_frame(0x100, bytes(8)))
    state.frame(0.5)
    monitor.tick(0.6)
    report = build_report(robot, logics, 0.6)
    bus = report["buses"][0]
    assert bus["controller_states"] == ["error-passive", "bus-off", "restarted", "error-active"]
    assert (bus["controller"], bus["tec"], bus["rec"]) == ("error-active", 0, 0)
    assert bus["detail"].startswith("error-active, ") and bus["detail"].endswith(", TEC 0 REC 0")
    assert "      controller error-active TEC 0 REC 0; passed through error-passive, bus-off, " \
           "restarted, error-active" in render_report(report).splitlines()
    assert "kernel" not in bus  # a virtual bus: no controller in the kernel
