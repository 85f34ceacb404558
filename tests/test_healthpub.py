"""The health report on the broker (``--publish-health``), against a real
mosquitto: retained on start and on each change, again at its period, the
last will when the agent dies, offline on a clean stop; the VDA 5050
mapping; bad topics refused."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from candiag.agent.healthpub import HealthPublisher, check_topic, vda5050_errors
from candiag.agent.runner import Agent
from candiag.errors import CandiagError
from tests.mqtt_fixtures import mosquitto  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
WAIT_S = 10.0  # generous: only for a message to arrive at all


class Subscriber:
    """A paho client of the test's own that collects what arrives on a topic."""

    def __init__(self, broker, topic: str) -> None:
        self.messages: queue.Queue = queue.Queue()
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"test-sub-{os.getpid()}-{id(self)}")
        self.client.on_message = lambda _c, _u, msg: self.messages.put(
            (bool(msg.retain), json.loads(msg.payload)))
        subscribed = threading.Event()
        self.client.on_subscribe = lambda *_a: subscribed.set()
        self.client.on_connect = lambda c, *_a: c.subscribe(topic, qos=1)
        self.client.connect(broker.host, broker.port)
        self.client.loop_start()
        assert subscribed.wait(WAIT_S)

    def next(self) -> tuple[bool, dict]:
        return self.messages.get(timeout=WAIT_S)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def report(healthy: bool, violated=(), phase="watching") -> dict:
    return {"model": "robot", "healthy": healthy, "violated": list(violated), "unknown": [],
            "components": {"drive": "canopen_node"},
            "observers": [{"id": o, "type": "heartbeat", "state": "violated", "detail": "silent"}
                          for o in violated],
            "agent": {"phase": phase, "abnormal": [], "given_up": [], "repairs": {}}}


def test_retained_on_start_and_on_each_change_offline_on_a_clean_stop(mosquitto):
    topic = f"fleet/{os.getpid()}/health-a"
    current = {"report": report(True)}
    pub = HealthPublisher(mosquitto.host, mosquitto.port, topic, lambda: current["report"],
                          model="robot", period_s=3600)
    pub.start()
    try:
        sub = Subscriber(mosquitto, topic)
        first = sub.next()[1]
        assert first["online"] is True and first["healthy"] is True and first["model"] == "robot"
        current["report"] = report(False, ["drive_heartbeat"], phase="repairing")
        pub.poke()
        second = sub.next()[1]
        assert (second["healthy"], second["violated"], second["agent"]["phase"]) == \
            (False, ["drive_heartbeat"], "repairing")
        pub.poke()  # nothing changed: nothing sent (the period is an hour)
        with pytest.raises(queue.Empty):
            sub.messages.get(timeout=0.5)
    finally:
        pub.stop()
    assert sub.next()[1] == {"model": "robot", "online": False, "healthy": False}
    sub.close()
    late = Subscriber(mosquitto, topic)  # a fleet manager that comes later: the retained one
    assert late.next() == (True, {"model": "robot", "online": False, "healthy": False})
    late.close()


def test_published_again_at_its_period_without_a_change(mosquitto):
    topic = f"fleet/{os.getpid()}/health-b"
    pub = HealthPublisher(mosquitto.host, mosquitto.port, topic, lambda: report(True),
                          model="robot", period_s=0.2)
    sub = Subscriber(mosquitto, topic)
    pub.start()
    try:
        assert sub.next()[1]["online"] is True
        assert sub.next()[1]["online"] is True  # no poke: the period
    finally:
        pub.stop()
    sub.close()


CHILD = """
import sys, threading
from candiag.agent.healthpub import HealthPublisher
pub = HealthPublisher(sys.argv[1], int(sys.argv[2]), sys.argv[3],
                      lambda: {"model": "robot", "healthy": True}, model="robot", fmt=sys.argv[4])
pub.start()
threading.Event().wait()
"""


@pytest.mark.parametrize("fmt", ["report", "vda5050"])
def test_an_agent_killed_leaves_its_last_will_offline(mosquitto, fmt):
    topic = f"fleet/{os.getpid()}/health-will-{fmt}"
    sub = Subscriber(mosquitto, topic)
    child = subprocess.Popen([sys.executable, "-c", CHILD, mosquitto.host, str(mosquitto.port),
                              topic, fmt], cwd=ROOT)
    try:
        assert sub.next()[1]["online"] is True
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        retained, will = sub.next()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        sub.close()
    assert will["online"] is False
    if fmt == "vda5050":
        (error,) = will["errors"]
        assert (error["errorType"], error["errorLevel"]) == ("candiagOffline", "WARNING")
    else:
        assert will == {"model": "robot", "online": False, "healthy": False}


def test_vda5050_errors_fatal_for_a_given_up_component_warnings_for_the_rest():
    r = report(False, ["drive_heartbeat"])
    r["components"]["Motion"] = "service"
    r["agent"].update(abnormal=["drive", "Motion"], given_up=["Motion"])
    errors = vda5050_errors(r)
    assert errors == [
        {"errorType": "componentPermanentFault", "errorLevel": "FATAL",
         "errorReferences": [{"referenceKey": "componentId", "referenceValue": "Motion"},
                             {"referenceKey": "componentKind", "referenceValue": "service"}],
         "errorDescription": "Motion: repairs given up (rate limit), safe state requested"},
        {"errorType": "componentAbnormal", "errorLevel": "WARNING",
         "errorReferences": [{"referenceKey": "componentId", "referenceValue": "drive"},
                             {"referenceKey": "componentKind", "referenceValue": "canopen_node"}],
         "errorDescription": "drive: diagnosed abnormal, agent watching"},
        {"errorType": "observerViolated", "errorLevel": "WARNING",
         "errorReferences": [{"referenceKey": "observerId", "referenceValue": "drive_heartbeat"},
                             {"referenceKey": "observerType", "referenceValue": "heartbeat"}],
         "errorDescription": "drive_heartbeat: silent"}]
    assert vda5050_errors(report(True)) == []


@pytest.mark.parametrize("topic", ["", "fleet/#", "fleet/+/health", "a\0b"])
def test_a_wildcard_or_empty_topic_is_refused(topic):
    with pytest.raises(CandiagError, match="a health topic is a plain MQTT topic"):
        check_topic(topic)


def test_a_topic_the_model_watches_is_refused(robot, tmp_path):
    with pytest.raises(CandiagError, match="the health topic 'robot/event/MotionDelta' is one the model watches"):
        Agent(robot, event_log=tmp_path / "e.jsonl", socket_path=None, log_dir=tmp_path,
              publish_health={"topic": "robot/event/MotionDelta"})


def test_run_with_publish_health_publishes_the_agents_report(mosquitto, tmp_path, robot):
    """The real agent's report, through the Agent's own wiring."""
    from dataclasses import replace
    from types import MappingProxyType

    comps = dict(robot.components)
    comps["mqtt"] = replace(comps["mqtt"], params=MappingProxyType(
        {**comps["mqtt"].params, "host": mosquitto.host, "port": mosquitto.port}))
    model = replace(robot, components=MappingProxyType(comps))
    topic = f"fleet/{os.getpid()}/health-agent"
    sub = Subscriber(mosquitto, topic)
    agent = Agent(model, event_log=tmp_path / "e.jsonl", socket_path=None, log_dir=tmp_path / "logs",
                  publish_health={"topic": topic, "format": "report", "period_s": 3600})
    thread = threading.Thread(target=agent.run, daemon=True)
    thread.start()
    try:
        first = sub.next()[1]
    finally:
        agent.stop()
        thread.join(timeout=30)
    assert first["online"] is True and first["model"] == "robot"
    assert {"healthy", "violated", "buses", "nodes", "services", "observers", "agent"} <= set(first)
    last = None
    while True:  # the offline message comes last
        try:
            last = sub.messages.get(timeout=WAIT_S)[1]
        except queue.Empty:
            break
        if last["online"] is False:
            break
    sub.close()
    assert last == {"model": "robot", "online": False, "healthy": False}
    assert not thread.is_alive()
