"""The emulated robot (candiag.robot) and the process source, with real
processes on a real mosquitto (127.0.0.1, a free port): each service alone
against a peer that plays its neighbours, the fault triggers, clean exits,
the whole robot at once, and CAN + Motion + Sonar with the emulated CANopen
nodes on a udp_multicast bus inside a private network namespace (this file
re-runs itself there: ``python -m tests.test_robot_services --netns``).
Every wait is a bounded poll; no process is left behind (autouse fixture).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterator

import paho.mqtt.client as paho
import psutil
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from candiag.model import load_model, parse_model
from candiag.robot import (
    CALL_CAN_DRIVE, CALL_CAN_SONAR, CALL_GOAL, CALL_LASER, CALL_MOTION, CALL_RANGESENSOR,
    EVENT_BEHAVIOR, EVENT_MOTION_DELTA, EVENT_OBJECT_MEASUREMENT, EVENT_PLAN, EVENT_WORLD_STATE,
    SERVICES,
)
from candiag.sources.processes import ProcessSource

from candiag.sources.broker import MosquittoBroker, find_mosquitto

from .mqtt_fixtures import NO_MOSQUITTO, BrokerAddress, mosquitto_restartable  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
ROBOT_YAML = ROOT / "models" / "robot.yaml"
#: The model runs ``python3``: spawn the venv's python3 so that the command
#: lines match the model's argv (the supervisor's rule compares basenames).
PYTHON3 = str(Path(sys.executable).with_name("python3")) \
    if Path(sys.executable).with_name("python3").exists() else sys.executable
MCAST_GROUP = "239.74.163.2"


# -- no process left behind ----------------------------------------------------
def _children() -> set[int]:
    return {p.pid for p in psutil.Process().children(recursive=True)}


@pytest.fixture(autouse=True)
def no_process_left() -> Iterator[None]:
    before = _children()
    yield
    deadline = time.monotonic() + 2.0
    while (left := _children() - before) and time.monotonic() < deadline:
        time.sleep(0.02)
    for pid in left:
        try:
            psutil.Process(pid).kill()
        except psutil.Error:
            pass
    assert not left, f"processes left behind: {sorted(left)}"


#: The services run in real time, and CI may run them on a loaded machine (one
#: core kept busy by another process took a service 1.1 s to start): the bounds
#: below only catch a service that does not start, answer or keep its period,
#: with room for the scheduler; how fast they do it are figures (printed here,
#: and benchmarks/recovery.py times restarts). Waits that let a fault engage
#: are polls with a deadline, never a fixed pause.
START_S = 10.0   # from a service's start to its first output
ANSWER_S = 1.0   # a call's answer
SLACK_S = 0.5    # a periodic output's gap beyond its period
STOP_S = 2.0     # a clean stop


def until(cond: Callable[[], bool], seconds: float = 10.0, what: str = "condition") -> None:
    """Poll ``cond`` every 10 ms until it holds; fail after ``seconds``."""
    deadline = time.monotonic() + seconds
    while not cond():
        assert time.monotonic() < deadline, f"not within {seconds:g} s: {what}"
        time.sleep(0.01)


# -- a peer on the broker: records, serves, calls, injects --------------------------
class Peer:
    """A raw paho client that plays the neighbours of the service under test."""

    def __init__(self, port: int, host: str = "127.0.0.1",
                 topics: tuple[str, ...] = ("robot/#", "candiag/#")) -> None:
        self.records: list[tuple[float, str, dict[str, Any]]] = []
        self.servers: dict[str, Callable[[dict[str, Any]], dict[str, Any] | None]] = {}
        self._cond = threading.Condition()
        self._ids = 0
        self._subscribed = threading.Event()
        self.client = paho.Client(CallbackAPIVersion.VERSION2, protocol=paho.MQTTv311)
        self.client.on_message = self._on_message
        self.client.on_socket_open = lambda _c, _u, sock: sock.setsockopt(
            socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client.on_subscribe = lambda *a: self._subscribed.set()
        self.client.connect(host, port)
        self.client.subscribe([(topic, 0) for topic in topics])
        self.client.loop_start()
        assert self._subscribed.wait(5), "peer not subscribed"

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    def _on_message(self, _c: Any, _u: Any, msg: paho.MQTTMessage) -> None:
        now = time.monotonic()
        try:
            doc = json.loads(msg.payload)
        except ValueError:
            return
        with self._cond:
            self.records.append((now, msg.topic, doc))
            self._cond.notify_all()
        if msg.topic.endswith("/request"):
            server = self.servers.get(msg.topic[: -len("/request")])
            answer = server(doc) if server is not None else None
            if answer is not None:
                self.publish(msg.topic[: -len("/request")] + "/response", {**answer, "id": doc["id"]})

    def publish(self, topic: str, doc: dict[str, Any]) -> None:
        self.client.publish(topic, json.dumps(doc))

    def wait_for(self, topic: str, timeout_s: float = 3.0, since: float = 0.0,
                 where: Callable[[dict[str, Any]], bool] = lambda d: True
                 ) -> tuple[float, dict[str, Any]] | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for t, top, doc in self.records:
                    if top == topic and t >= since and where(doc):
                        return t, doc
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def times(self, topic: str, since: float = 0.0, until: float = float("inf")) -> list[float]:
        with self._cond:
            return [t for t, top, _ in self.records if top == topic and since <= t < until]

    def docs(self, topic: str, since: float = 0.0) -> list[dict[str, Any]]:
        with self._cond:
            return [d for t, top, d in self.records if top == topic and t >= since]

    def call(self, topic: str, doc: dict[str, Any] | None = None,
             timeout_s: float = ANSWER_S) -> tuple[dict[str, Any] | None, float]:
        self._ids += 1
        corr = f"peer-{self._ids}"
        t0 = time.monotonic()
        self.publish(topic + "/request", {**(doc or {}), "id": corr})
        found = self.wait_for(topic + "/response", timeout_s, t0, lambda d: d.get("id") == corr)
        return (found[1], found[0] - t0) if found else (None, timeout_s)

    def inject(self, service: str, fault: str, **args: Any) -> dict[str, Any]:
        t0 = time.monotonic()
        self.publish(f"candiag/inject/{service}", {"fault": fault, **args})
        found = self.wait_for(f"candiag/inject/{service}/ack", START_S, t0)
        assert found is not None, f"no ack of {fault} from {service}"
        return found[1]

    def ready(self, service: str, seconds: float = START_S) -> None:
        """Until ``service`` takes its fault triggers (it has subscribed):
        ``clear``, which changes nothing, sent until it is acknowledged. A
        trigger sent before is lost, as MQTT loses what nobody subscribed to."""
        deadline = time.monotonic() + seconds
        while True:
            t0 = time.monotonic()
            self.publish(f"candiag/inject/{service}", {"fault": "clear"})
            if self.wait_for(f"candiag/inject/{service}/ack", 0.2, t0) is not None:
                return
            assert time.monotonic() < deadline, f"{service} took no trigger within {seconds:g} s"


class NoDelayMosquitto(MosquittoBroker):
    """The fixtures' mosquitto with ``set_tcp_nodelay true``: without it
    mosquitto holds a message that follows another to the same subscriber
    closely for about 40 ms (Nagle's algorithm against delayed ACKs), and a
    peer subscribed to everything sees gaps and latencies that no service
    made."""

    def write_config(self) -> None:
        super().write_config()
        with open(self.config_path, "a") as config:
            config.write("set_tcp_nodelay true\n")


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[BrokerAddress]:
    if find_mosquitto() is None:
        pytest.skip(NO_MOSQUITTO)
    b = NoDelayMosquitto(workdir=tmp_path_factory.mktemp("mosquitto"))
    b.start()
    yield BrokerAddress(b.name, b.host, b.port)
    b.close()


@pytest.fixture
def peer(broker: BrokerAddress) -> Iterator[Peer]:
    p = Peer(broker.port)
    yield p
    p.close()


def gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:])]


# -- running services ---------------------------------------------------------------
class Robot:
    """Starts services as processes (``python3 -m candiag.robot NAME``) and
    takes them all down at the end."""

    def __init__(self, port: int, log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.env = {**os.environ, "CANDIAG_MQTT_PORT": str(port), **(env or {})}
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.started_at: dict[str, float] = {}

    def start(self, name: str, **env: str) -> subprocess.Popen[bytes]:
        with open(self.log_dir / f"{name}.log", "ab") as log:
            # a session of its own, as the supervisor starts it: a signal to
            # its group never reaches the test
            proc = subprocess.Popen([PYTHON3, "-m", "candiag.robot", name], cwd=ROOT,
                                    env={**self.env, **env}, stdin=subprocess.DEVNULL,
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.started_at[name] = time.monotonic()
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 1.0
        for proc in self.procs.values():
            try:
                proc.wait(max(0.01, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def robot(broker: BrokerAddress, tmp_path: Path) -> Iterator[Robot]:
    r = Robot(broker.port, tmp_path)
    yield r
    r.close()


@pytest.fixture(scope="module")
def model() -> Any:
    return load_model(ROBOT_YAML)


def fake_drive() -> Callable[[dict[str, Any]], dict[str, Any] | None]:
    """A CAN_2 server: an ideal drive integrating the requested velocity."""
    state = {"position": 0, "at": time.monotonic()}

    def serve(request: dict[str, Any]) -> dict[str, Any]:
        now = time.monotonic()
        state["position"] += round(int(request.get("velocity", 0)) * (now - state["at"]))
        state["at"] = now
        return {"position": state["position"], "velocity": int(request.get("velocity", 0)),
                "age_ms": 5}
    return serve


def cpu_stalled(source: ProcessSource, service: str, seconds: float = 0.3) -> bool:
    """Whether ``service``'s CPU time stood still for ``seconds``."""
    first = source.sample(time.monotonic())[service]
    time.sleep(seconds)
    second = source.sample(time.monotonic())[service]
    assert first is not None and second is not None, f"{service} not sampled"
    return first.cpu_s == second.cpu_s


def cpu_progress(source: ProcessSource, service: str, seconds: float,
                 every_s: float = 0.1) -> list[tuple[float, float, int]]:
    """(time, cpu_s, threads) every ``every_s`` for ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        now = time.monotonic()
        sample = source.sample(now)[service]
        assert sample is not None and sample.alive, f"{service} not sampled"
        out.append((now, sample.cpu_s, sample.threads))
        time.sleep(every_s)
    return out


# ===================================================================================
# each service alone against the broker
# ===================================================================================
def test_vision_publishes_object_measurement_every_100_ms(robot: Robot, peer: Peer) -> None:
    robot.start("vision")
    first = peer.wait_for(EVENT_OBJECT_MEASUREMENT, 3.0)
    assert first is not None
    assert first[0] - robot.started_at["vision"] < START_S
    t0 = first[0]
    time.sleep(1.0)
    times = peer.times(EVENT_OBJECT_MEASUREMENT, t0, t0 + 1.0)
    assert 5 <= len(times) <= 15 and max(gaps(times)) < 0.1 + SLACK_S, gaps(times)
    kinds = {o["kind"] for o in first[1]["objects"]}
    assert kinds == {"ball", "goal"}


def test_laser_serves_a_scan(robot: Robot, peer: Peer) -> None:
    robot.start("laser")
    peer.ready("Laser")
    answers = [peer.call(CALL_LASER) for _ in range(5)]
    assert all(a is not None and len(a["ranges"]) == 37 for a, _ in answers)
    print(f"laser answers within {max(latency for _, latency in answers) * 1000:.1f} ms")


def test_worldmodel_answers_each_measurement_at_once(robot: Robot, peer: Peer) -> None:
    robot.start("worldmodel")
    for seq in range(1, 200):  # until it is up
        peer.publish(EVENT_OBJECT_MEASUREMENT, {"seq": seq, "objects": []})
        if peer.wait_for(EVENT_WORLD_STATE, 0.05) is not None:
            break
    peer.publish(EVENT_MOTION_DELTA, {"seq": 1, "dx": 250})
    latencies = []
    for seq in range(1000, 1010):
        t0 = time.monotonic()
        peer.publish(EVENT_OBJECT_MEASUREMENT, {
            "seq": seq, "objects": [{"kind": "ball", "x": 10 * seq, "y": 0}]})
        found = peer.wait_for(EVENT_WORLD_STATE, ANSWER_S, t0,
                              lambda d, s=seq: d["measurement"] == s)
        assert found is not None
        latencies.append(found[0] - t0)
        time.sleep(0.02)
    # at once: the median a few ms on a quiet machine
    assert statistics.median(latencies) < 0.1, latencies
    last = peer.docs(EVENT_WORLD_STATE)[-1]
    assert last["pose"] == 250 and last["objects"][0]["kind"] == "ball"


def test_motion_needs_can_answers_and_runs_six_threads(robot: Robot, peer: Peer, model: Any) -> None:
    peer.servers[CALL_CAN_DRIVE] = fake_drive()
    proc = robot.start("motion")
    first = peer.wait_for(EVENT_MOTION_DELTA, 3.0)
    assert first is not None and first[0] - robot.started_at["motion"] < START_S
    answer, latency = peer.call(CALL_MOTION, {"velocity": 1000})
    assert answer is not None and answer["target"] == 1000
    t0 = time.monotonic()
    time.sleep(1.0)
    deltas = peer.times(EVENT_MOTION_DELTA, t0)
    requests = peer.times(CALL_CAN_DRIVE + "/request", t0)
    assert 10 <= len(deltas) <= 25 and max(gaps(deltas)) < 0.05 + SLACK_S, gaps(deltas)
    assert abs(len(deltas) - len(requests)) <= 1  # one MotionDelta per answer
    assert peer.docs(CALL_CAN_DRIVE + "/request")[-1]["velocity"] == 1000  # ramped up
    assert psutil.Process(proc.pid).num_threads() == 6
    # no answers from CAN: no MotionDelta, but it goes on calling
    del peer.servers[CALL_CAN_DRIVE]
    t1 = time.monotonic() + 0.1
    time.sleep(0.6)
    assert peer.times(EVENT_MOTION_DELTA, t1) == []
    assert len(peer.times(CALL_CAN_DRIVE + "/request", t1)) >= 4  # every 50 ms


def test_sonar_serves_ranges_only_while_fresh(robot: Robot, peer: Peer) -> None:
    peer.servers[CALL_CAN_SONAR] = lambda _r: {"ranges": [1000, 1100, 1200, 1300]}
    robot.start("sonar")
    assert peer.wait_for(CALL_CAN_SONAR + "/request", 3.0) is not None
    time.sleep(0.3)
    answer, latency = peer.call(CALL_RANGESENSOR)
    assert answer is not None and answer["ranges"] == [1000, 1100, 1200, 1300]
    requests = peer.times(CALL_CAN_SONAR + "/request")
    assert max(gaps(requests)) < 0.1 + SLACK_S
    del peer.servers[CALL_CAN_SONAR]
    time.sleep(0.45)
    assert peer.call(CALL_RANGESENSOR, timeout_s=0.2)[0] is None


def test_goallocator_serves_goal_only_while_laser_is_fresh(robot: Robot, peer: Peer) -> None:
    peer.servers[CALL_LASER] = lambda _r: {"ranges": [3000] * 18 + [8000] + [3000] * 18}
    robot.start("goallocator")
    assert peer.wait_for(CALL_LASER + "/request", 3.0) is not None
    peer.publish(EVENT_OBJECT_MEASUREMENT, {"seq": 1, "objects": [{"kind": "goal", "x": 9000, "y": 5}]})
    time.sleep(0.3)
    answer, _ = peer.call(CALL_GOAL)
    assert answer is not None and answer["goal"]["bearing_deg"] == 90
    assert answer["goal"]["x"] == 9000
    del peer.servers[CALL_LASER]
    time.sleep(0.45)
    assert peer.call(CALL_GOAL, timeout_s=0.2)[0] is None


def test_behaviorengine_calls_its_servers_and_publishes_behavior(robot: Robot, peer: Peer) -> None:
    robot.start("behaviorengine")
    first = peer.wait_for(EVENT_BEHAVIOR, 3.0)
    assert first is not None and first[0] - robot.started_at["behaviorengine"] < START_S
    peer.servers[CALL_MOTION] = lambda r: {"target": r.get("velocity")}
    peer.servers[CALL_RANGESENSOR] = lambda _r: {"ranges": [2000] * 4}
    peer.servers[CALL_GOAL] = lambda _r: {"goal": {"bearing_deg": 90}}
    t0 = time.monotonic()
    for seq in range(10):
        peer.publish(EVENT_WORLD_STATE, {"seq": seq, "objects": [{"kind": "ball"}]})
        peer.publish(EVENT_PLAN, {"seq": seq, "steps": ["approach_ball", "score"]})
        time.sleep(0.1)
    for topic in (CALL_MOTION, CALL_RANGESENSOR, CALL_GOAL):
        times = peer.times(topic + "/request", t0)
        assert len(times) >= 5 and max(gaps(times)) < 0.1 + SLACK_S, topic
    behaviors = peer.times(EVENT_BEHAVIOR, t0)
    assert len(behaviors) >= 5 and max(gaps(behaviors)) < 0.1 + SLACK_S
    assert peer.docs(EVENT_BEHAVIOR)[-1]["behavior"] == "approach_ball"
    assert peer.docs(CALL_MOTION + "/request")[-1]["velocity"] == 800


def test_planner_plans_only_while_worldstate_is_fresh(robot: Robot, peer: Peer) -> None:
    robot.start("planner")
    t0 = time.monotonic()
    for seq in range(15):
        peer.publish(EVENT_WORLD_STATE, {"seq": seq, "objects": [{"kind": "ball"}]})
        time.sleep(0.1)
    plans = peer.times(EVENT_PLAN, t0)
    assert len(plans) >= 3 and max(gaps(plans)) < 0.2 + SLACK_S
    assert peer.docs(EVENT_PLAN)[-1]["steps"] == ["approach_ball", "score"]
    time.sleep(0.45)
    t1 = time.monotonic()
    time.sleep(0.4)
    assert peer.times(EVENT_PLAN, t1) == []


def test_can_alone_answers_nothing_without_nodes_and_makes_progress(
        robot: Robot, peer: Peer, model: Any) -> None:
    """On its own virtual bus no node answers: no fresh data, no answer.
    Its CPU time still advances between any two samples 100 ms apart, as
    the progress observer needs (read from the process's nanosecond CPU
    clock: psutil's cpu_times, in 10 ms ticks, would not move that often
    at this load; the netns test records how often they do)."""
    proc = robot.start("can")
    peer.ready("CAN")
    assert peer.call(CALL_CAN_DRIVE, {"velocity": 0}, 0.2)[0] is None
    assert peer.call(CALL_CAN_SONAR, None, 0.2)[0] is None
    source = ProcessSource(model, {"CAN": proc.pid}.get)
    samples = cpu_progress(source, "CAN", 1.0)
    assert {threads for _, _, threads in samples} == {4}  # main, paho, sync, reader
    assert all(b[1] > a[1] for a, b in zip(samples, samples[1:])), "CPU time stalled"
    source.close()


def test_unknown_service_and_unopenable_bus_exit_2(robot: Robot) -> None:
    bad = subprocess.run([PYTHON3, "-m", "candiag.robot", "nosuch"], cwd=ROOT,
                         capture_output=True, text=True, timeout=10)
    assert bad.returncode == 2 and "usage:" in bad.stderr
    proc = robot.start("can", CANDIAG_CAN_INTERFACE="nosuchinterface")
    assert proc.wait(5) == 2
    assert "cannot open the bus: interface=nosuchinterface" in robot.log("can")


# ===================================================================================
# faults and stopping
# ===================================================================================
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_a_service_cleanly(robot: Robot, peer: Peer, sig: signal.Signals) -> None:
    proc = robot.start("behaviorengine")
    assert peer.wait_for(EVENT_BEHAVIOR, 3.0) is not None
    t0 = time.monotonic()
    proc.send_signal(sig)
    assert proc.wait(STOP_S) == 0  # about 100 ms on a quiet machine
    assert "stopped: service=BehaviorEngine" in robot.log("behaviorengine")


def test_deadlock_stops_cpu_and_keeps_threads(robot: Robot, peer: Peer, model: Any) -> None:
    peer.servers[CALL_CAN_DRIVE] = fake_drive()
    proc = robot.start("motion")
    assert peer.wait_for(EVENT_MOTION_DELTA, 3.0) is not None
    source = ProcessSource(model, {"Motion": proc.pid}.get)
    healthy = cpu_progress(source, "Motion", 0.6, 0.2)
    assert all(b[1] > a[1] for a, b in zip(healthy, healthy[1:]))
    # BehaviorEngine's part: MotionControl calls keep coming in
    stop_calls = threading.Event()

    def calls() -> None:
        while not stop_calls.wait(0.1):
            peer.call(CALL_MOTION, {"velocity": 0}, 0.05)
    caller = threading.Thread(target=calls)
    caller.start()
    try:
        assert peer.inject("Motion", "deadlock")["ok"]
        until(lambda: cpu_stalled(source, "Motion"), what="Motion's CPU time stops")
        t0 = time.monotonic()
        stuck = cpu_progress(source, "Motion", 1.0, 0.1)
    finally:
        stop_calls.set()
        caller.join()
    assert len({cpu for _, cpu, _ in stuck}) == 1, "CPU time still advances"
    assert {threads for _, _, threads in stuck} == {6}
    assert peer.times(EVENT_MOTION_DELTA, t0) == []
    assert peer.call(CALL_MOTION, {}, 0.2)[0] is None
    # SIGINT cannot stop stuck workers; SIGTERM ends it with status 1
    proc.send_signal(signal.SIGINT)
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(0.5)
    t1 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(STOP_S) == 1
    log = robot.log("motion")
    assert "stop stuck: service=Motion workers=can-io,ramp,pose,watchdog" in log
    source.close()


def test_crash_ends_the_process(robot: Robot, peer: Peer) -> None:
    killed = robot.start("vision")
    coded = robot.start("laser")
    assert peer.wait_for(EVENT_OBJECT_MEASUREMENT, 3.0) is not None
    peer.ready("Vision")
    peer.ready("Laser")
    peer.publish("candiag/inject/Vision", {"fault": "crash"})
    peer.publish("candiag/inject/Laser", {"fault": "crash", "code": 3})
    assert killed.wait(2) == -signal.SIGKILL
    assert coded.wait(2) == 3


def test_lose_and_hang_threads(robot: Robot, peer: Peer, model: Any) -> None:
    peer.servers[CALL_CAN_DRIVE] = fake_drive()
    proc = robot.start("motion")
    assert peer.wait_for(EVENT_MOTION_DELTA, 3.0) is not None
    source = ProcessSource(model, {"Motion": proc.pid}.get)
    assert peer.inject("Motion", "lose_threads", n=2)["ok"]
    until(lambda: source.sample(time.monotonic())["Motion"].threads == 4,  # type: ignore[union-attr]
          what="two of Motion's workers exit")
    t0 = time.monotonic()
    after = cpu_progress(source, "Motion", 0.5, 0.1)
    # pose and watchdog are gone (once, under load, one sample in between read 5)
    assert after[-1][2] == 4, after
    assert len(peer.times(EVENT_MOTION_DELTA, t0)) >= 3  # can-io goes on (every 50 ms)
    acked = time.monotonic()
    assert peer.inject("Motion", "hang_thread")["ok"]  # can-io, worker 0
    # can-io hangs at its next step: a MotionDelta already on its way may come
    until(lambda: not peer.times(EVENT_MOTION_DELTA, time.monotonic() - 0.3)
          and time.monotonic() - acked > 0.3, what="MotionDelta stops")
    t1 = time.monotonic()
    hung = cpu_progress(source, "Motion", 0.6, 0.2)
    assert {threads for _, _, threads in hung} == {4}
    assert peer.times(EVENT_MOTION_DELTA, t1) == []
    assert hung[-1][1] > hung[0][1]  # ramp and paho still work
    answer, _ = peer.call(CALL_MOTION, {"velocity": 5})
    assert answer is not None and answer["target"] == 5
    refused = peer.inject("Motion", "hang_thread", thread="nosuch")
    assert not refused["ok"] and "no worker 'nosuch'" in refused["error"]
    proc.send_signal(signal.SIGTERM)  # a hung thread cannot be joined
    assert proc.wait(2) == 1
    source.close()


def test_silent_slow_and_clear(robot: Robot, peer: Peer) -> None:
    peer.servers[CALL_CAN_DRIVE] = fake_drive()
    robot.start("motion")
    assert peer.wait_for(EVENT_MOTION_DELTA, 3.0) is not None
    assert peer.inject("Motion", "silent", output="MotionDelta")["ok"]
    t0 = time.monotonic() + 0.05
    time.sleep(0.5)
    assert peer.times(EVENT_MOTION_DELTA, t0) == []
    assert len(peer.times(CALL_CAN_DRIVE + "/request", t0)) >= 3  # only that output
    assert peer.inject("Motion", "clear")["ok"]
    assert peer.inject("Motion", "slow", factor=3)["ok"]
    t1 = time.monotonic() + 0.2
    time.sleep(1.1)
    slow = gaps(peer.times(EVENT_MOTION_DELTA, t1))
    assert slow and 0.12 < statistics.median(slow) < 0.15 + SLACK_S, slow  # 3 x 50 ms
    refused = peer.inject("Motion", "silent", output="robot/event/Nothing")
    assert not refused["ok"] and "no output" in refused["error"]
    assert not peer.inject("Motion", "explode")["ok"]


def test_a_service_reconnects_when_the_broker_comes_back(
        mosquitto_restartable: Any, tmp_path: Path) -> None:  # noqa: F811
    broker = mosquitto_restartable
    robot = Robot(broker.port, tmp_path)
    try:
        robot.start("vision")
        peer = Peer(broker.port)
        assert peer.wait_for(EVENT_OBJECT_MEASUREMENT, 3.0) is not None
        peer.close()
        broker.stop()
        time.sleep(0.3)
        broker.start()
        peer = Peer(broker.port)
        t0 = time.monotonic()
        found = peer.wait_for(EVENT_OBJECT_MEASUREMENT, 4.0)
        peer.close()
        assert found is not None and found[0] - t0 < 3.0
    finally:
        robot.close()


# ===================================================================================
# the whole robot at once (CAN on its own virtual bus: no nodes, no CAN data)
# ===================================================================================
FIRST_OUTPUT = {  # what each service sends first, to time its start-up
    "laser": CALL_LASER + "/response", "vision": EVENT_OBJECT_MEASUREMENT,
    "motion": CALL_CAN_DRIVE + "/request", "sonar": CALL_CAN_SONAR + "/request",
    "worldmodel": EVENT_WORLD_STATE, "goallocator": CALL_LASER + "/request",
    "behaviorengine": EVENT_BEHAVIOR, "planner": EVENT_PLAN,
    "can": "candiag/inject/CAN/ack",
}


#: Bounds that only catch a service that does not start or stalls: how FAST they
#: start is a figure (printed here; benchmarks/recovery.py times restarts), and a
#: loaded machine (one core kept busy) took over 1 s for one of them.
START_BOUND_S, GAP_BOUND_S = 10.0, 1.0


def test_the_whole_robot_runs_and_each_service_starts(robot: Robot, peer: Peer) -> None:
    for name in SERVICES:
        robot.start(name)
    t0 = time.monotonic()
    while peer.wait_for("candiag/inject/CAN/ack", 0.02) is None and time.monotonic() - t0 < 3:
        peer.publish("candiag/inject/CAN", {"fault": "clear"})  # CAN sends nothing else here
    time.sleep(1.5)
    startup = {}
    for name, topic in FIRST_OUTPUT.items():
        found = peer.wait_for(topic, 0.1)
        assert found is not None, f"{name} never sent {topic}"
        startup[name] = found[0] - robot.started_at[name]
    assert max(startup.values()) < START_BOUND_S, startup
    t1 = time.monotonic() - 1.0
    for topic in (EVENT_OBJECT_MEASUREMENT, EVENT_WORLD_STATE, EVENT_PLAN, EVENT_BEHAVIOR):
        times = peer.times(topic, t1)  # periodic: 100-200 ms on a quiet machine
        assert len(times) >= 2 and max(gaps(times)) < GAP_BOUND_S, topic
    for call in (CALL_MOTION, CALL_GOAL, CALL_LASER):  # answered
        assert peer.times(call + "/response", t1), call
    for call in (CALL_CAN_DRIVE, CALL_CAN_SONAR, CALL_RANGESENSOR):  # no node data
        assert peer.times(call + "/request", t1) and not peer.times(call + "/response", t1), call
    assert peer.times(EVENT_MOTION_DELTA, t1) == []
    print("start-up to first output (ms): " + ", ".join(
        f"{k}={v * 1000:.0f}" for k, v in startup.items()))


# ===================================================================================
# the process source
# ===================================================================================
SLEEPER = ("import threading, time\nthreading.Thread(target=time.sleep, args=(30,)).start()\n"
           "print('ready', flush=True)\ntime.sleep(30)\n")


def _sleeper(tag: str) -> subprocess.Popen:
    """A SLEEPER process, returned once its second thread runs (it says so):
    on a loaded machine a fixed pause before sampling it was not enough."""
    proc = subprocess.Popen([PYTHON3, "-c", SLEEPER, tag], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline() == "ready\n", tag
    return proc


def _sleeper_model(pid_file: Path) -> Any:
    cmd = json.dumps(SLEEPER)
    return parse_model(
        "name: procs\nservices:\n"
        f"  known: {{run: [{PYTHON3}, -c, {cmd}, known]}}\n"
        f"  byfile: {{backend: observe, pid_file: {pid_file}}}\n"
        f"  bycmd: {{run: [{PYTHON3}, -c, {cmd}, bycmd]}}\n"
        "  nowhere: {run: [nosuchprogram, x]}\n", "procs")


@pytest.mark.parametrize("reader", ["proc", "psutil"])
def test_process_source_finds_and_samples(tmp_path: Path, reader: str) -> None:
    pid_file = tmp_path / "byfile.pid"
    model = _sleeper_model(pid_file)
    spawn = _sleeper
    known, byfile, bycmd = spawn("known"), spawn("byfile"), spawn("bycmd")
    procs = [known, byfile, bycmd]
    try:
        pid_file.write_text(f"{byfile.pid}\n")
        time.sleep(0.3)
        source = ProcessSource(model, {"known": known.pid}.get, rescan_s=0.5, reader=reader)
        assert source.services == ("known", "byfile", "bycmd", "nowhere")
        now = 100.0
        got = source.sample(now)
        assert got["nowhere"] is None and source.scans == 1
        for sid, proc in (("known", known), ("byfile", byfile), ("bycmd", bycmd)):
            s = got[sid]
            assert s is not None and s.pid == proc.pid and s.alive and not s.zombie, sid
            assert s.threads == 2 and 5 < s.rss_mb < 200 and s.cpu_s > 0, (sid, s)
        assert source.sample(now + 0.1)["bycmd"].pid == bycmd.pid  # type: ignore[union-attr]
        assert source.scans == 1  # "nowhere" is still missing, but within rescan_s: no scan
        # restarted outside candiag: found again after rescan_s
        bycmd.kill()
        bycmd.wait()
        assert source.sample(now + 0.2)["bycmd"] is None
        bycmd = spawn("bycmd")
        procs.append(bycmd)
        time.sleep(0.3)
        again = source.sample(now + 0.8)["bycmd"]
        assert again is not None and again.pid == bycmd.pid
        # a zombie (ended, not reaped) is not alive
        known.kill()
        deadline = time.monotonic() + 2
        while psutil.Process(known.pid).status() != psutil.STATUS_ZOMBIE:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        # the pidfd turns readable once every thread of it is gone, which may
        # be a moment after /proc shows the leader a zombie: within a sample or two
        zombie = source.sample(now + 0.9)["known"]
        deadline = time.monotonic() + 1.0
        while zombie is not None and zombie.alive and time.monotonic() < deadline:
            time.sleep(0.01)
            zombie = source.sample(now + 0.9)["known"]
        assert zombie is not None and zombie.zombie and not zombie.alive
        known.wait()
        assert source.sample(now + 1.0)["known"] is None
        source.close()
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


# ===================================================================================
# CAN, Motion and Sonar with the emulated nodes, inside a private network namespace
# ===================================================================================
def _unshare_reason() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs unshare and ip (util-linux, iproute2)"
    try:
        probe = subprocess.run(["unshare", "--net", "true"], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare --net failed: {exc}"
    if probe.returncode != 0:
        return f"unshare --net not permitted: {probe.stderr.decode(errors='replace').strip()}"
    return None


def test_can_motion_sonar_with_emulated_nodes_in_a_netns() -> None:
    reason = _unshare_reason()
    if reason is not None:
        pytest.skip(reason)
    # unshare execs the helper: SIGTERM reaches it and it cleans up after itself
    helper = subprocess.Popen(["unshare", "--net", sys.executable, "-m", "tests.test_robot_services",
                               "--netns"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True)
    try:
        out, err = helper.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        helper.terminate()
        out, err = helper.communicate(timeout=10)
    lines = [line for line in out.splitlines() if line.startswith("RESULT ")]
    assert helper.returncode == 0 and lines, f"helper failed:\n{out}\n{err[-3000:]}"
    r = json.loads(lines[-1][len("RESULT "):])
    print("netns figures: " + json.dumps(r["figures"]))
    failed = [name for name, ok in r["checks"].items() if not ok]
    assert r["checks"] and not failed, (failed, r["figures"])


def _netns_scenario() -> dict[str, Any]:
    """Runs inside the namespace: lo up with multicast, a broker, the nodes
    on udp_multicast in this process, a sniffer, and CAN, Motion and Sonar."""
    import can

    from candiag.emulate import NodeSpec, run_nodes
    from candiag.model.types import NMTState

    for argv in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                 ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
        subprocess.run(argv, check=True)
    checks: dict[str, bool] = {}
    figures: dict[str, Any] = {}
    work = Path(tempfile.mkdtemp(prefix="candiag-netns-"))
    mqtt = NoDelayMosquitto(workdir=work)
    mqtt.start()
    node_bus = can.Bus(interface="udp_multicast", channel=MCAST_GROUP)
    sniff_bus = can.Bus(interface="udp_multicast", channel=MCAST_GROUP)
    frames: list[tuple[float, int, bytes]] = []
    sniffing = threading.Event()

    def sniff() -> None:
        while not sniffing.is_set():
            msg = sniff_bus.recv(0.05)
            if msg is not None:  # the kernel's stamp: the sniffer's own delays are not the bus's
                at = time.monotonic() - max(0.0, time.time() - msg.timestamp)
                frames.append((at, msg.arbitration_id, bytes(msg.data)))
    sniffer = threading.Thread(target=sniff)
    sniffer.start()
    network = run_nodes([NodeSpec("drive", 2, ROOT / "models/eds/drive.eds", 100, "drive"),
                         NodeSpec("sonar", 3, ROOT / "models/eds/sonar.eds", 100, "sonar")],
                        node_bus)
    robot = Robot(mqtt.port, work, {"CANDIAG_CAN_INTERFACE": "udp_multicast",
                                      "CANDIAG_CAN_CHANNEL": MCAST_GROUP})
    peer = Peer(mqtt.port)

    def frames_of(cob_id: int, since: float) -> list[tuple[float, bytes]]:
        return [(t, d) for t, c, d in list(frames) if c == cob_id and t >= since]
    try:
        can_proc = robot.start("can")
        robot.start("motion")
        robot.start("sonar")
        first = peer.wait_for(CALL_CAN_DRIVE + "/response", 5.0)
        checks["can answers"] = first is not None
        figures["can_startup_to_first_answer_ms"] = round(
            (first[0] - robot.started_at["can"]) * 1000) if first else None
        time.sleep(0.3)
        checks["nmt start at start-up"] = any(d == b"\x01\x00" for _, d in frames_of(0, 0))
        checks["nodes operational"] = all(n.state is NMTState.OPERATIONAL for n in network)
        t0 = time.monotonic()
        # psutil's cpu_times move in 10 ms ticks: a figure, not a check (the
        # process source reads the nanosecond CPU clock)
        watched = {"CAN": psutil.Process(can_proc.pid),
                   "Motion": psutil.Process(robot.procs["motion"].pid)}
        ticks: dict[str, list[float]] = {name: [] for name in watched}
        for _ in range(11):
            for name, proc in watched.items():
                ticks[name].append(sum(proc.cpu_times()[:2]))
            peer.call(CALL_MOTION, {"velocity": 1000})  # BehaviorEngine's part
            time.sleep(0.1)
        figures["psutil_cpu_times_advanced_in_every_500ms_window"] = {
            name: all(v[i + 5] > v[i] for i in range(len(v) - 5)) for name, v in ticks.items()}
        syncs = [t for t, d in frames_of(0x080, t0) if d == b""]
        sync_gaps = gaps(syncs)
        figures["sync_gap_ms"] = {"min": round(min(sync_gaps) * 1000, 1),
                                  "mean": round(statistics.mean(sync_gaps) * 1000, 1),
                                  "max": round(max(sync_gaps) * 1000, 1)}
        # kernel stamps: no burst (a gap under 5 ms), none missed, 20 ms on average
        checks["sync every 20 ms"] = 5e-3 < min(sync_gaps) and max(sync_gaps) < 0.02 + SLACK_S \
            and 0.017 < statistics.mean(sync_gaps) < 0.03
        deltas = peer.times(EVENT_MOTION_DELTA, t0)
        checks["motion delta every 50 ms"] = len(deltas) >= 10 and \
            max(gaps(deltas)) < 0.05 + SLACK_S
        last = peer.docs(EVENT_MOTION_DELTA)[-1]
        checks["drive follows rpdo1"] = last["velocity"] == 1000 and last["dx"] > 0
        rpdo = frames_of(0x202, t0)
        checks["rpdo1 carries the velocity"] = bool(rpdo) and rpdo[-1][1] == (1000).to_bytes(4, "little")
        ranges, _ = peer.call(CALL_RANGESENSOR)
        checks["sonar ranges from node 3"] = ranges is not None and all(
            900 <= r <= 2100 for r in ranges["ranges"])
        # a silent drive: CAN_2 goes unanswered, MotionDelta stops; the sonar goes on
        network["drive"].faults.silence()
        time.sleep(0.2)
        t1 = time.monotonic()
        time.sleep(0.5)
        checks["silent drive: no motion delta"] = peer.times(EVENT_MOTION_DELTA, t1) == []
        checks["silent drive: no CAN_2 answer"] = peer.times(CALL_CAN_DRIVE + "/response", t1) == []
        checks["silent drive: sonar still answers"] = peer.call(CALL_RANGESENSOR)[0] is not None
        network["drive"].faults.silence(False)
        # a power cycle: boot-up, CAN starts the node again, data flows again
        t2 = time.monotonic()
        network["drive"].power_cycle()
        back = peer.wait_for(EVENT_MOTION_DELTA, 2.0, t2 + 0.05)
        checks["boot-up seen, node started again"] = any(
            d == b"\x01\x00" for _, d in frames_of(0, t2)) and back is not None
        figures["power_cycle_to_motion_delta_ms"] = round((back[0] - t2) * 1000) if back else None
        # a deadlocked CAN: no SYNC, no CPU progress, same threads, Motion and Sonar starve
        model = load_model(ROBOT_YAML)
        source = ProcessSource(model, {"CAN": can_proc.pid}.get)
        checks["can has 4 threads"] = source.sample(0.0)["CAN"].threads == 4  # type: ignore
        checks["deadlock injected"] = peer.inject("CAN", "deadlock")["ok"]
        until(lambda: cpu_stalled(source, "CAN"), what="CAN's CPU time stops")
        t3 = time.monotonic()
        stuck = cpu_progress(source, "CAN", 0.8, 0.1)
        checks["deadlock: cpu stalls"] = len({cpu for _, cpu, _ in stuck}) == 1
        checks["deadlock: threads stay"] = {n for _, _, n in stuck} == {4}
        checks["deadlock: no sync"] = frames_of(0x080, t3) == []
        checks["deadlock: no motion delta"] = peer.times(EVENT_MOTION_DELTA, t3) == []
        checks["deadlock: no range sensor"] = peer.call(CALL_RANGESENSOR, timeout_s=0.2)[0] is None
        can_proc.send_signal(signal.SIGTERM)
        checks["deadlocked CAN ends on SIGTERM"] = can_proc.wait(2) == 1
        source.close()
    except Exception:  # reported with the checks so far
        checks["scenario ran to its end"] = False
        figures["error"] = traceback.format_exc()
    finally:
        peer.close()
        robot.close()
        network.stop()
        sniffing.set()
        sniffer.join()
        node_bus.shutdown()
        sniff_bus.shutdown()
        mqtt.close()
        shutil.rmtree(work, ignore_errors=True)
    return {"checks": checks, "figures": figures}


if __name__ == "__main__":
    if sys.argv[1:] != ["--netns"]:
        sys.exit("usage: unshare --net python -m tests.test_robot_services --netns")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(3))  # run the finally clauses
    result = _netns_scenario()
    print("RESULT " + json.dumps(result), flush=True)
    sys.exit(0)


def test_process_source_asks_the_supervisor_only_when_its_process_is_gone(tmp_path: Path) -> None:
    """A systemd supervisor answers pid() with a systemctl call: asking it at
    every sample (10 Hz, every service) would cost more than the agent."""
    model = _sleeper_model(tmp_path / "unused.pid")
    first = _sleeper("known")
    second: subprocess.Popen | None = None
    current = {"known": first.pid}
    asked: list[str] = []

    def pid_of(sid: str) -> int | None:
        asked.append(sid)
        return current.get(sid)

    try:
        time.sleep(0.2)
        source = ProcessSource(model, pid_of, rescan_s=10.0)
        for i in range(20):
            assert source.sample(100.0 + i * 0.1)["known"].pid == first.pid  # type: ignore[union-attr]
        assert asked.count("known") == 1  # once, to find it
        first.kill()
        first.wait()
        second = _sleeper("known")
        current["known"] = second.pid  # restarted by the supervisor
        time.sleep(0.2)
        again = source.sample(103.0)["known"]
        assert again is not None and again.pid == second.pid
        assert asked.count("known") == 2
        source.sample(103.1)
        assert asked.count("known") == 2
        source.close()
    finally:
        for proc in (first, second):
            if proc is not None:
                proc.kill()
                proc.wait()


def test_process_source_reads_alive_only_services_in_full_once_a_second(tmp_path: Path) -> None:
    """Liveness from one poll over pidfds; /proc/PID/stat only where an
    observer needs more than life, or every full_every samples."""
    cmd = json.dumps(SLEEPER)
    model = parse_model(
        "name: procs\nservices:\n"
        f"  lives: {{run: [{PYTHON3}, -c, {cmd}, lives]}}\n"
        f"  counted: {{run: [{PYTHON3}, -c, {cmd}, counted]}}\n"
        "observers:\n"
        "  lives_alive: {type: alive, service: lives}\n"
        "  counted_threads: {type: threads, service: counted, min: 2}\n", "procs")
    lives = _sleeper("lives")
    counted = _sleeper("counted")
    try:
        time.sleep(0.3)
        source = ProcessSource(model, {"lives": lives.pid, "counted": counted.pid}.get,
                               full_every=5)
        if not hasattr(os, "pidfd_open"):
            pytest.skip("no pidfd here: every sample reads /proc")
        assert source.needs_stat == {"counted"}
        rounds = [source.sample(100.0 + i * 0.1) for i in range(15)]
        lives_samples = [r["lives"] for r in rounds]
        assert all(s is not None and s.alive and s.threads == 2 for s in lives_samples)
        # read afresh at its first 5 samples (a process just found is starting
        # up), then at every 5th; the same object between
        fresh = [i for i in range(1, 15) if lives_samples[i] is not lives_samples[i - 1]]
        assert fresh == [1, 2, 3, 4, 9, 14]
        counted_samples = [r["counted"] for r in rounds]
        assert len({id(s) for s in counted_samples}) == 15  # read at every sample
        lives.kill()
        lives.wait()  # reaped: gone, not a zombie
        time.sleep(0.05)
        assert source.sample(102.0)["lives"] is None  # at the next sample, not the 5th
        source.close()
    finally:
        for proc in (lives, counted):
            proc.kill()
            proc.wait()


@pytest.fixture
def lives() -> Iterator[tuple[Any, subprocess.Popen, Any]]:
    """A model of one service, ``lives`` (alive observer), its SLEEPER
    process, and a Waker; the process killed and the Waker closed after."""
    from candiag.waker import Waker

    cmd = json.dumps(SLEEPER)
    model = parse_model(
        "name: procs\nservices:\n"
        f"  lives: {{run: [{PYTHON3}, -c, {cmd}, lives]}}\n"
        "observers:\n  lives_alive: {type: alive, service: lives}\n", "procs")
    proc = _sleeper("lives")
    waker = Waker()
    try:
        yield model, proc, waker
    finally:
        proc.kill()
        proc.wait()
        waker.close()


def test_process_source_with_a_waker_ends_its_sleep_when_a_process_ends(lives) -> None:
    """The pidfds watched by the sampler's Waker: the end of a process ends
    the sleep at once (watched_ready), the sample after it sees it gone and
    unwatches it, so that the next sleeps last their time again."""
    if not hasattr(os, "pidfd_open"):
        pytest.skip("no pidfd here")
    model, proc, waker = lives
    source = ProcessSource(model, {"lives": proc.pid}.get, waker=waker)
    assert source.sample(0.1)["lives"].alive
    assert source.ends_seen_at_once
    assert waker.sleep(0.05) is False and not waker.watched_ready  # alive: the sleep lasts
    proc.kill()
    t0 = time.monotonic()
    assert waker.sleep(30.0) is True and waker.watched_ready  # ended: woken, not at 30 s
    assert time.monotonic() - t0 < 20.0
    proc.wait()
    assert source.sample(0.2)["lives"] is None  # seen gone at that sample
    assert waker.sleep(0.05) is False and not waker.watched_ready  # and unwatched
    source.close()


def test_process_source_without_pidfds_says_ends_are_not_seen_at_once(lives) -> None:
    """The psutil reader keeps no pidfd: the sampler must poll for ends."""
    model, proc, waker = lives
    source = ProcessSource(model, {"lives": proc.pid}.get, waker=waker, reader="psutil")
    assert source.sample(0.1)["lives"].alive
    assert not source.ends_seen_at_once
    assert not ProcessSource(model, {"lives": proc.pid}.get).ends_seen_at_once  # no waker
