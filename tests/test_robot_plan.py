"""A whole repair plan on the emulated robot with real processes and real
signals: a deadlocked Motion; BehaviorEngine and Motion are restarted in the
paper's order, every other service keeps its pid."""

from __future__ import annotations

import json
import time
import uuid

import psutil
import pytest

from candiag.demo.environment import BusChoice
from candiag.demo.robot import demo_model
from candiag.repair import plan_repair
from candiag.sources.broker import MosquittoBroker, accepts, find_mosquitto, free_port
from candiag.supervisor import Supervisor

pytestmark = pytest.mark.skipif(find_mosquitto() is None, reason="needs mosquitto "
                                "(apt-get install mosquitto)")


def cpu_s(pid: int) -> float:
    times = psutil.Process(pid).cpu_times()
    return times.user + times.system


def test_deadlocked_motion_restarts_behaviorengine_and_motion_only(tmp_path):
    import paho.mqtt.client as mqtt

    before_children = {p.pid for p in psutil.Process().children(recursive=True)}
    port = free_port()
    broker = MosquittoBroker(port, tmp_path / "broker")
    broker.write_config()
    # a virtual bus is private to the CAN service's process: enough here
    model = demo_model(BusChoice("virtual", f"plan-{uuid.uuid4().hex}", "virtual"), broker.argv(), port)
    sup = Supervisor(model, tmp_path / "logs")
    services = [c for c, comp in model.components.items() if comp.kind.value == "service"]
    client = None
    try:
        sup.start("mqtt", ready=lambda: accepts("127.0.0.1", port))
        for service in services:
            sup.start(service)
        before = {s: sup.pid(s) for s in services}
        assert all(before.values())
        client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv311)
        client.connect("127.0.0.1", port)
        client.loop_start()
        acks: list[dict] = []
        client.on_message = lambda c, u, m: acks.append(json.loads(m.payload))
        client.subscribe("candiag/inject/Motion/ack", qos=1)
        # Motion takes triggers once it has subscribed (on a loaded machine later
        # than any fixed pause): "clear", which changes nothing, until acknowledged
        deadline = time.monotonic() + 10
        while not acks:
            assert time.monotonic() < deadline, "Motion took no trigger within 10 s"
            client.publish("candiag/inject/Motion", json.dumps({"fault": "clear"}), qos=1)
            time.sleep(0.2)
        client.publish("candiag/inject/Motion", json.dumps({"fault": "deadlock"}), qos=1).wait_for_publish(2)
        while True:  # really deadlocked: its CPU time stops (psutil's 10 ms ticks)
            assert time.monotonic() < deadline + 10, "Motion's CPU time never stopped"
            stuck = cpu_s(before["Motion"])
            time.sleep(0.4)
            if any(a.get("fault") == "deadlock" for a in acks) and cpu_s(before["Motion"]) == stuck:
                break

        plan = plan_repair(model, ["Motion"])
        result = sup.execute(plan)
        assert result.ok, result
        assert [(s.action.value if hasattr(s.action, "value") else s.action, s.component)
                for s in result.steps] == [("stop", "BehaviorEngine"), ("stop", "Motion"),
                                           ("start", "Motion"), ("start", "BehaviorEngine")]
        starts = {s.component: s.started_at for s in result.steps if str(getattr(s.action, "value", s.action)) == "start"}
        assert starts["Motion"] < starts["BehaviorEngine"]
        motion_stop = next(s for s in result.steps if s.component == "Motion")
        assert [name for name, _ in motion_stop.result.signals][:2] == ["SIGINT", "SIGTERM"]  # it ignored SIGINT

        after = {s: sup.pid(s) for s in services}
        changed = sorted(s for s in services if after[s] != before[s])
        assert changed == ["BehaviorEngine", "Motion"]
        assert not psutil.pid_exists(before["Motion"]) or \
            psutil.Process(before["Motion"]).status() == psutil.STATUS_ZOMBIE
        answers = []
        client.on_message = lambda c, u, m: answers.append(m.topic)
        client.subscribe("robot/call/motion/response")
        deadline = time.monotonic() + 5
        while not answers and time.monotonic() < deadline:
            time.sleep(0.02)
        assert answers  # the new Motion answers the new BehaviorEngine's calls
    finally:
        if client is not None:
            client.loop_stop()
            client.disconnect()
        sup.stop_all()
    leftovers = [p for p in psutil.Process().children(recursive=True) if p.is_running()
                 and p.pid not in before_children and p.status() != psutil.STATUS_ZOMBIE]
    assert leftovers == []
