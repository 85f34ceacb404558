"""The robot's services above the bus (the paper's Fig. 1; CAN is in
:mod:`.canbus`). Periods leave the model's observers a wide margin:

=================  ======================================================
Laser              serves LaserScan (a synthetic scan, 25 Hz acquisition)
Vision             ObjectMeasurement every 100 ms
Motion             calls CAN_2 every 50 ms; MotionDelta after each answer;
                   serves MotionControl; exactly 6 threads (the paper)
Sonar              calls CAN_1 every 100 ms; serves RangeSensor while its
                   data is fresh (< 300 ms)
WorldModel         WorldState at once after each ObjectMeasurement;
                   consumes MotionDelta
GoalLocator        calls LaserScan every 100 ms; serves Goal while its laser
                   data is fresh (< 300 ms); consumes ObjectMeasurement
BehaviorEngine     calls MotionControl, RangeSensor and Goal every 100 ms
                   each; Behavior every 100 ms; consumes WorldState, Plan
Planner            Plan every 200 ms while its WorldState is fresh
                   (< 400 ms); consumes Behavior
=================  ======================================================

Every service has at least two workers (so that ``deadlock`` has two
threads to lock against each other); the thread count of each is
``2 + workers``.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from typing import Any

from . import (
    CALL_CAN_DRIVE, CALL_CAN_SONAR, CALL_GOAL, CALL_LASER, CALL_MOTION, CALL_RANGESENSOR,
    EVENT_BEHAVIOR, EVENT_MOTION_DELTA, EVENT_OBJECT_MEASUREMENT, EVENT_PLAN, EVENT_WORLD_STATE,
)
from .base import Json, RobotService


def _fresh(at: float | None, now: float, max_age_s: float) -> bool:
    return at is not None and now - at < max_age_s


def _age_ms(at: float | None, now: float) -> int | None:
    return None if at is None else round((now - at) * 1000)


def _wrap_int32(value: int) -> int:
    return (value + 2**31) % 2**32 - 2**31


# -- hardware level -----------------------------------------------------------
class LaserService(RobotService):
    """A laser scanner: ``acquire`` reads raw scans (25 Hz), ``process``
    smooths the latest one; LaserScan answers with the processed scan."""

    name = "Laser"
    outputs = {"LaserScan": CALL_LASER}
    BEAMS = 37  # 0..180 degrees, every 5

    def setup(self) -> None:
        self.raw: list[int] | None = None
        self.scan: list[int] | None = None
        self.seq = 0
        self.worker("acquire", 0.04, self._acquire)
        self.worker("process", 0.1, self._process)
        self.serve(CALL_LASER, self._laser)

    def _acquire(self) -> None:
        t = self.clock()
        raw = [round(4000 + 1500 * math.sin(math.radians(5 * i) + t / 5.0)) for i in range(self.BEAMS)]
        with self.lock:
            self.raw = raw

    def _process(self) -> None:
        with self.lock:
            raw = self.raw
        if raw is None:
            return
        scan = [round((raw[max(i - 1, 0)] + raw[i] + raw[min(i + 1, len(raw) - 1)]) / 3)
                for i in range(len(raw))]
        with self.lock:
            self.scan = scan
            self.seq += 1

    def _laser(self, _request: Json) -> Json | None:
        if self.scan is None:
            return None
        return {"seq": self.seq, "ranges": self.scan}


# -- continuous level ---------------------------------------------------------
class VisionService(RobotService):
    """Image processing: ``capture`` grabs frames (30 Hz), ``detect`` finds
    the ball and the goal in the latest one and publishes
    ObjectMeasurement every 100 ms."""

    name = "Vision"
    outputs = {"ObjectMeasurement": EVENT_OBJECT_MEASUREMENT}

    def setup(self) -> None:
        self.frame = 0
        self.frame_at: float | None = None
        self.seq = 0
        self.worker("capture", 1 / 30, self._capture)
        self.worker("detect", 0.1, self._detect)

    def _capture(self) -> None:
        with self.lock:
            self.frame += 1
            self.frame_at = self.clock()

    def _detect(self) -> None:
        with self.lock:
            frame, at = self.frame, self.frame_at
            if at is None:
                return
            self.seq += 1
            seq = self.seq
        phase = at / 4.0
        objects = [{"kind": "ball", "x": round(2000 + 1500 * math.cos(phase)),
                    "y": round(1000 * math.sin(phase)), "confidence": 0.9},
                   {"kind": "goal", "x": 9000, "y": 0, "confidence": 0.8}]
        self.publish(EVENT_OBJECT_MEASUREMENT, {"seq": seq, "frame": frame, "objects": objects})


class MotionService(RobotService):
    """The omni-directional drive's controller, 6 threads in all (main,
    paho, and 4 workers): ``can-io`` calls CAN_2 with the commanded
    velocity every 50 ms and publishes MotionDelta after each answer;
    ``ramp`` moves the command towards the target (acceleration limit);
    ``pose`` estimates the speed from the odometry; ``watchdog`` zeroes the
    target when no MotionControl came for a second."""

    name = "Motion"
    outputs = {"MotionDelta": EVENT_MOTION_DELTA, "MotionControl": CALL_MOTION}
    ACCEL = 4000.0        # counts/s^2
    MAX_VELOCITY = 5000   # counts/s
    COMMAND_TIMEOUT_S = 1.0

    def setup(self) -> None:
        self.uses(CALL_CAN_DRIVE)
        self.target = 0
        self.command = 0.0
        self.commanded_at = self.clock()
        self.position: int | None = None
        self.velocity = 0
        self.odometry_at: float | None = None
        self.travelled = 0
        self.speed = 0.0
        self._mark = 0
        self.seq = 0
        self.worker("can-io", 0.05, self._can_io)
        self.worker("ramp", 0.02, self._ramp)
        self.worker("pose", 0.1, self._pose)
        self.worker("watchdog", 0.1, self._watchdog)
        self.serve(CALL_MOTION, self._control)

    def _can_io(self) -> None:
        with self.lock:
            velocity = round(self.command)
        # a timeout within the period: a silent CAN slows nothing down
        answer = self.call(CALL_CAN_DRIVE, {"velocity": velocity}, timeout_s=0.045)
        if answer is None:
            return
        with self.lock:
            position = int(answer["position"])
            dx = 0 if self.position is None else _wrap_int32(position - self.position)
            self.position, self.velocity = position, int(answer["velocity"])
            self.odometry_at = self.clock()
            self.travelled += dx
            self.seq += 1
            doc = {"seq": self.seq, "dx": dx, "position": position, "velocity": self.velocity}
        self.publish(EVENT_MOTION_DELTA, doc)

    def _ramp(self) -> None:
        with self.lock:
            limit = self.ACCEL * 0.02
            self.command += max(-limit, min(limit, self.target - self.command))

    def _pose(self) -> None:
        with self.lock:
            self.speed = (self.travelled - self._mark) / 0.1
            self._mark = self.travelled

    def _watchdog(self) -> None:
        with self.lock:
            if self.target and self.clock() - self.commanded_at > self.COMMAND_TIMEOUT_S:
                self.target = 0

    def _control(self, request: Json) -> Json:
        now = self.clock()
        if "velocity" in request:
            self.target = max(-self.MAX_VELOCITY, min(self.MAX_VELOCITY, int(request["velocity"])))
            self.commanded_at = now
        return {"target": self.target, "command": round(self.command), "position": self.position,
                "velocity": self.velocity, "speed": round(self.speed),
                "odometry_age_ms": _age_ms(self.odometry_at, now)}


class SonarService(RobotService):
    """The sonar ring: ``can-io`` calls CAN_1 every 100 ms, ``filter`` keeps
    the median of the last three readings; RangeSensor answers only while
    the readings are fresh."""

    name = "Sonar"
    outputs = {"RangeSensor": CALL_RANGESENSOR}
    FRESH_S = 0.3

    def setup(self) -> None:
        self.uses(CALL_CAN_SONAR)
        self.history: deque[list[int]] = deque(maxlen=3)
        self.read_at: float | None = None
        self.ranges: list[int] | None = None
        self.worker("can-io", 0.1, self._can_io)
        self.worker("filter", 0.1, self._filter)
        self.serve(CALL_RANGESENSOR, self._range)

    def _can_io(self) -> None:
        answer = self.call(CALL_CAN_SONAR)
        if answer is None:
            return
        with self.lock:
            self.history.append([int(r) for r in answer["ranges"]])
            self.read_at = self.clock()

    def _filter(self) -> None:
        with self.lock:
            if self.history:
                self.ranges = [round(statistics.median(col)) for col in zip(*self.history)]

    def _range(self, _request: Json) -> Json | None:
        now = self.clock()
        if self.ranges is None or not _fresh(self.read_at, now, self.FRESH_S):
            return None
        return {"ranges": self.ranges, "age_ms": _age_ms(self.read_at, now)}


class WorldModelService(RobotService):
    """Sensor fusion: WorldState right after each ObjectMeasurement (from
    paho's thread); ``predict`` extrapolates the objects, ``forget`` drops
    those not seen for a second; MotionDelta moves the robot's pose."""

    name = "WorldModel"
    outputs = {"WorldState": EVENT_WORLD_STATE}
    FORGET_S = 1.0

    def setup(self) -> None:
        self.objects: dict[str, dict[str, Any]] = {}
        self.pose = 0
        self.seq = 0
        self.handle(EVENT_OBJECT_MEASUREMENT, self._measured)
        self.handle(EVENT_MOTION_DELTA, self._moved)
        self.worker("predict", 0.05, self._predict)
        self.worker("forget", 0.2, self._forget)

    def _measured(self, doc: Json) -> None:
        now = self.clock()
        for obj in doc.get("objects", ()):
            old = self.objects.get(obj["kind"])
            vx = 0.0
            if old is not None and now > old["seen"]:
                vx = (obj["x"] - old["x"]) / (now - old["seen"])
            self.objects[obj["kind"]] = {"x": obj["x"], "y": obj["y"], "vx": vx, "seen": now,
                                         "px": obj["x"]}
        self.seq += 1
        self.publish(EVENT_WORLD_STATE, {
            "seq": self.seq, "measurement": doc.get("seq"), "pose": self.pose,
            "objects": [{"kind": k, "x": round(o["px"]), "y": o["y"]} for k, o in self.objects.items()],
        })

    def _moved(self, doc: Json) -> None:
        self.pose += int(doc.get("dx", 0))

    def _predict(self) -> None:
        with self.lock:
            now = self.clock()
            for obj in self.objects.values():
                obj["px"] = obj["x"] + obj["vx"] * (now - obj["seen"])

    def _forget(self) -> None:
        with self.lock:
            now = self.clock()
            for kind in [k for k, o in self.objects.items() if now - o["seen"] > self.FORGET_S]:
                del self.objects[kind]


class GoalLocatorService(RobotService):
    """``laser-io`` calls LaserScan every 100 ms; ``locate`` combines the
    scan with Vision's goal; Goal answers only while the scan is fresh."""

    name = "GoalLocator"
    outputs = {"Goal": CALL_GOAL}
    FRESH_S = 0.3

    def setup(self) -> None:
        self.uses(CALL_LASER)
        self.ranges: list[int] | None = None
        self.scan_at: float | None = None
        self.seen: Json | None = None
        self.goal: Json | None = None
        self.handle(EVENT_OBJECT_MEASUREMENT, self._measured)
        self.worker("laser-io", 0.1, self._laser_io)
        self.worker("locate", 0.1, self._locate)
        self.serve(CALL_GOAL, self._goal)

    def _measured(self, doc: Json) -> None:
        for obj in doc.get("objects", ()):
            if obj.get("kind") == "goal":
                self.seen = obj

    def _laser_io(self) -> None:
        answer = self.call(CALL_LASER)
        if answer is None:
            return
        with self.lock:
            self.ranges = [int(r) for r in answer["ranges"]]
            self.scan_at = self.clock()

    def _locate(self) -> None:
        with self.lock:
            if self.ranges is None:
                return
            far = max(range(len(self.ranges)), key=self.ranges.__getitem__)
            goal = {"bearing_deg": 5 * far, "range": self.ranges[far]}
            if self.seen is not None:
                goal.update(x=self.seen["x"], y=self.seen["y"])
            self.goal = goal

    def _goal(self, _request: Json) -> Json | None:
        now = self.clock()
        if self.goal is None or not _fresh(self.scan_at, now, self.FRESH_S):
            return None
        return {"goal": self.goal, "age_ms": _age_ms(self.scan_at, now)}


class BehaviorEngineService(RobotService):
    """Executes the plan: one worker per call (MotionControl, RangeSensor,
    Goal, each every 100 ms, so that one silent server stalls only its own
    worker) and ``decide``, which publishes Behavior every 100 ms whatever
    its inputs say."""

    name = "BehaviorEngine"
    outputs = {"Behavior": EVENT_BEHAVIOR}
    FRESH_S = 0.3
    CRUISE = 800  # counts/s

    def setup(self) -> None:
        for topic in (CALL_MOTION, CALL_RANGESENSOR, CALL_GOAL):
            self.uses(topic)
        self.velocity = 0
        self.answers: dict[str, tuple[Json, float]] = {}
        self.world: Json | None = None
        self.plan: Json | None = None
        self.behavior = "idle"
        self.seq = 0
        self.handle(EVENT_WORLD_STATE, self._world)
        self.handle(EVENT_PLAN, self._plan)
        self.worker("motion-io", 0.1, lambda: self._ask(CALL_MOTION, True))
        self.worker("sonar-io", 0.1, lambda: self._ask(CALL_RANGESENSOR))
        self.worker("goal-io", 0.1, lambda: self._ask(CALL_GOAL))
        self.worker("decide", 0.1, self._decide)

    def _world(self, doc: Json) -> None:
        self.world = doc

    def _plan(self, doc: Json) -> None:
        self.plan = doc

    def _ask(self, topic: str, command: bool = False) -> None:
        request = None
        if command:
            with self.lock:
                request = {"velocity": self.velocity}
        answer = self.call(topic, request)
        if answer is not None:
            with self.lock:
                self.answers[topic] = (answer, self.clock())

    def _latest(self, topic: str, now: float) -> Json | None:
        found = self.answers.get(topic)
        return found[0] if found is not None and now - found[1] < self.FRESH_S else None

    def _decide(self) -> None:
        with self.lock:
            now = self.clock()
            sonar = self._latest(CALL_RANGESENSOR, now)
            step = (self.plan or {}).get("steps", ["idle"])[0]
            if sonar is not None and min(sonar["ranges"]) < 400:
                behavior, velocity = "avoid", 0
            elif step == "approach_ball" and self.world is not None:
                behavior, velocity = "approach_ball", self.CRUISE
            elif step == "score" and self._latest(CALL_GOAL, now) is not None:
                behavior, velocity = "score", self.CRUISE // 2
            else:
                behavior, velocity = "idle", 0
            self.behavior, self.velocity = behavior, velocity
            self.seq += 1
            doc = {"seq": self.seq, "behavior": behavior, "velocity": velocity,
                   "plan": (self.plan or {}).get("seq")}
        self.publish(EVENT_BEHAVIOR, doc)


# -- top level ------------------------------------------------------------------
class PlannerService(RobotService):
    """Symbolic planning: ``plan`` publishes a Plan every 200 ms while its
    WorldState is fresh; ``review`` notices a behavior stuck in ``avoid``
    and plans around it."""

    name = "Planner"
    outputs = {"Plan": EVENT_PLAN}
    FRESH_S = 0.4

    def setup(self) -> None:
        self.world: Json | None = None
        self.world_at: float | None = None
        self.behaviors: deque[str] = deque(maxlen=10)
        self.blocked = False
        self.seq = 0
        self.handle(EVENT_WORLD_STATE, self._world)
        self.handle(EVENT_BEHAVIOR, self._behavior)
        self.worker("plan", 0.2, self._plan)
        self.worker("review", 0.5, self._review)

    def _world(self, doc: Json) -> None:
        self.world, self.world_at = doc, self.clock()

    def _behavior(self, doc: Json) -> None:
        self.behaviors.append(str(doc.get("behavior")))

    def _plan(self) -> None:
        with self.lock:
            if self.world is None or not _fresh(self.world_at, self.clock(), self.FRESH_S):
                return
            kinds = {o.get("kind") for o in self.world.get("objects", ())}
            steps = (["reposition", "approach_ball"] if self.blocked else
                     ["approach_ball", "score"] if "ball" in kinds else ["search"])
            self.seq += 1
            doc = {"seq": self.seq, "steps": steps, "world": self.world.get("seq")}
        self.publish(EVENT_PLAN, doc)

    def _review(self) -> None:
        with self.lock:
            self.blocked = len(self.behaviors) == self.behaviors.maxlen and all(
                b == "avoid" for b in self.behaviors)
