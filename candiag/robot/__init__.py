"""The emulated robot: the paper's services (Fig. 1) as real processes.

``python3 -m candiag.robot SERVICE`` runs one service of ``models/robot.yaml``
(``can``, ``laser``, ``vision``, ``motion``, ``sonar``, ``worldmodel``,
``goallocator``, ``behaviorengine``, ``planner``). They talk over an MQTT
broker (``CANDIAG_MQTT_HOST``/``CANDIAG_MQTT_PORT``); the CAN service also
owns the CAN bus (``CANDIAG_CAN_INTERFACE``/``CANDIAG_CAN_CHANNEL``) where
the emulated drive (node 2) and sonar (node 3) of :mod:`candiag.emulate`
live. The framework (threads, calls, and the fault triggers on
``candiag/inject/<Service>``: crash, deadlock, hang_thread, lose_threads,
silent, slow, clear) is documented in :mod:`.base`; the
services are in :mod:`.services` and, the one that needs python-can,
:mod:`.canbus`. Services are loaded lazily from :data:`SERVICES`, so a
service that does not touch the bus never imports python-can.
"""

from __future__ import annotations

import importlib

# -- the robot's topics (models/robot.yaml) -----------------------------------
CALL_CAN_SONAR = "robot/call/can/sonar"        # CAN_1: CAN -> Sonar
CALL_CAN_DRIVE = "robot/call/can/drive"        # CAN_2: CAN -> Motion
CALL_MOTION = "robot/call/motion"              # MotionControl: Motion -> BehaviorEngine
CALL_RANGESENSOR = "robot/call/rangesensor"    # RangeSensor: Sonar -> BehaviorEngine
CALL_LASER = "robot/call/laser"                # LaserScan: Laser -> GoalLocator
CALL_GOAL = "robot/call/goal"                  # Goal: GoalLocator -> BehaviorEngine
EVENT_MOTION_DELTA = "robot/event/MotionDelta"
EVENT_OBJECT_MEASUREMENT = "robot/event/ObjectMeasurement"
EVENT_WORLD_STATE = "robot/event/WorldState"
EVENT_PLAN = "robot/event/Plan"
EVENT_BEHAVIOR = "robot/event/Behavior"

#: argv name -> (module, class).
SERVICES: dict[str, tuple[str, str]] = {
    "can": ("candiag.robot.canbus", "CanService"),
    "laser": ("candiag.robot.services", "LaserService"),
    "vision": ("candiag.robot.services", "VisionService"),
    "motion": ("candiag.robot.services", "MotionService"),
    "sonar": ("candiag.robot.services", "SonarService"),
    "worldmodel": ("candiag.robot.services", "WorldModelService"),
    "goallocator": ("candiag.robot.services", "GoalLocatorService"),
    "behaviorengine": ("candiag.robot.services", "BehaviorEngineService"),
    "planner": ("candiag.robot.services", "PlannerService"),
}


def service_class(name: str) -> type:
    """The class of the service ``name`` (a key of :data:`SERVICES`)."""
    try:
        module, cls = SERVICES[name]
    except KeyError:
        raise KeyError(f"unknown service {name!r} (known: {', '.join(SERVICES)})") from None
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]


__all__ = [
    "CALL_CAN_DRIVE", "CALL_CAN_SONAR", "CALL_GOAL", "CALL_LASER", "CALL_MOTION", "CALL_RANGESENSOR",
    "EVENT_BEHAVIOR", "EVENT_MOTION_DELTA", "EVENT_OBJECT_MEASUREMENT", "EVENT_PLAN",
    "EVENT_WORLD_STATE", "SERVICES", "service_class",
]
