from __future__ import annotations

import pytest

from candiag.errors import ModelError
from candiag.model.overrides import apply_overrides


def test_overrides_change_bus_and_broker(robot):
    model = apply_overrides(robot, ["can0.interface=socketcan", "can0.channel=vcan0", "mqtt.port=18830"])
    assert model.components["can0"].params["interface"] == "socketcan"
    assert model.components["can0"].params["channel"] == "vcan0"
    assert model.components["mqtt"].params["port"] == 18830
    assert robot.components["can0"].params["interface"] == "virtual"  # the original is untouched


def test_bad_overrides_are_all_reported(robot):
    with pytest.raises(ModelError) as info:
        apply_overrides(robot, ["can0", "warp.port=1", "Motion.run=x", "mqtt.port=high"])
    assert info.value.problems == [
        "--set can0: expected COMPONENT.PARAM=VALUE, got 'can0'",
        "--set warp.port=1: expected one of the known components (BehaviorEngine, CAN, GoalLocator, "
        "Laser, Motion, Planner, Sonar, Vision, WorldModel, can0, drive, mqtt, sonar), got 'warp'",
        "--set Motion.run=x: expected a bus's interface, channel or bitrate or a broker's host or "
        "port, got 'run'",
        "--set mqtt.port=high: expected an integer, got 'high'",
    ]


def test_numeric_overrides_are_range_checked(robot):
    with pytest.raises(ModelError) as info:
        apply_overrides(robot, ["mqtt.port=70000", "can0.bitrate=" + "9" * 5000, "can0.bitrate=²"])
    assert info.value.problems == [
        "--set port: expected a port in 1..65535, got '70000'",
        "--set bitrate: expected a bitrate in bit/s in 1..8000000, got '" + "9" * 100
        + "'... (5000 characters)",
        "--set can0.bitrate=²: expected an integer, got '²'",
    ]
