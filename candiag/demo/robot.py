"""The emulated robot of models/robot.yaml, live: emulated drive and sonar
nodes, the paper's services as real processes, an MQTT broker, and the
agent watching and repairing them. Faults are pulled one at a time.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Callable

from ..errors import CandiagError
from ..model import Model, load_model
from ..model.types import Backend, Kind
from .environment import BusChoice

logger = logging.getLogger(__name__)

ROBOT_YAML = Path(__file__).resolve().parents[2] / "models" / "robot.yaml"


@dataclass(frozen=True)
class Fault:
    name: str
    description: str
    expected: tuple[str, ...]
    how: str  # kill, service, node, broker
    target: str
    payload: dict


FAULTS: tuple[Fault, ...] = (
    Fault("kill-worldmodel", "kill WorldModel (SIGKILL)", ("WorldModel",), "kill", "WorldModel", {}),
    Fault("deadlock-motion", "deadlock Motion (two threads, two locks)", ("Motion",), "service",
          "Motion", {"fault": "deadlock"}),
    Fault("deadlock-can", "deadlock the CAN service", ("CAN",), "service", "CAN", {"fault": "deadlock"}),
    Fault("silence-drive", "silence the drive node (its transmit path hangs)", ("drive",), "node",
          "drive", {"fault": "mute", "on": True}),
    Fault("preop-sonar", "drop the sonar node to pre-operational", ("sonar",), "node", "sonar",
          {"fault": "preop"}),
    Fault("emcy-drive", "raise an EMCY on the drive (0x4210 temperature)", ("drive",), "node",
          "drive", {"fault": "emcy", "code": 0x4210, "register": 0x09}),
    Fault("stop-broker", "stop the MQTT broker", ("mqtt",), "broker", "mqtt", {}),
)
FAULTS_BY_NAME = {f.name: f for f in FAULTS}


def demo_model(bus: BusChoice, broker_argv: list[str], port: int, python: str = sys.executable,
               path: Path = ROBOT_YAML) -> Model:
    """models/robot.yaml on the chosen bus, with the broker run by candiag
    and the services started with this Python."""
    model = load_model(path)
    env = {"CANDIAG_MQTT_HOST": "127.0.0.1", "CANDIAG_MQTT_PORT": str(port),
           "CANDIAG_CAN_INTERFACE": bus.interface, "CANDIAG_CAN_CHANNEL": bus.channel}
    components = {}
    for cid, comp in model.components.items():
        params = dict(comp.params)
        if comp.kind is Kind.BUS:
            params.update(interface=bus.interface, channel=bus.channel)
        elif comp.kind is Kind.BROKER:
            params.update(port=port, run=tuple(broker_argv), backend=Backend.PROCESS.value)
        elif comp.kind is Kind.SERVICE and params.get("run"):
            run = list(params["run"])
            if run[0] in ("python3", "python"):
                run[0] = python
            params.update(run=tuple(run), env=MappingProxyType({**dict(params.get("env") or {}), **env}))
        components[cid] = replace(comp, params=MappingProxyType(params))
    return replace(model, components=MappingProxyType(components), source=str(path))


class DemoRobot:
    """Everything the demo starts; :meth:`close` ends all of it."""

    def __init__(self, bus: BusChoice, workdir: Path, on_event: Callable[[dict], None],
                 settle_s: float | None = None, metrics: tuple[str, int] | None = None,
                 adapt: Callable[[Model], Model] | None = None,
                 path: Path = ROBOT_YAML) -> None:
        """``adapt`` changes the demo model before it is used (the VM tests
        widen the observers' windows for a slower machine); ``path`` is the
        model file (default models/robot.yaml; the VM tier runs a smaller
        robot of its own), whose emulated nodes ``candiag emulate`` runs."""
        from ..agent.runner import Agent
        from ..sources.broker import accepts, free_port, make_broker

        self.bus = bus
        self.workdir = workdir
        port = free_port()
        self.broker = make_broker(port, workdir / "broker")
        self.broker.write_config()
        self.path = path
        self.model = demo_model(bus, self.broker.argv(), port, path=path)
        if adapt is not None:
            self.model = adapt(self.model)
        self.port = port
        host = "127.0.0.1"
        self.agent = Agent(self.model, event_log=workdir / "events.jsonl",
                           socket_path=workdir / "agent.sock", log_dir=workdir / "logs",
                           settle_s=settle_s, launch=True, stop_on_exit=True, on_event=on_event,
                           ready_checks={"mqtt": lambda: accepts(host, port)}, metrics=metrics)
        self.emulator: subprocess.Popen[str] | None = None
        self._thread: threading.Thread | None = None
        self._publisher = None

    # -- up and down -------------------------------------------------------------
    def start(self) -> None:
        self.emulator = start_emulator(self.path, self.bus, self.workdir)
        self._thread = threading.Thread(target=self.agent.run, name="agent", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.agent.stop()
        if self._thread is not None:
            self._thread.join(timeout=60)
        if self._publisher is not None:
            try:
                self._publisher.loop_stop()
                self._publisher.disconnect()
            except Exception:  # noqa: BLE001 - closing down: say so, go on
                logger.debug("demo publisher close failed", exc_info=True)
        if self.emulator is not None:
            stop_emulator(self.emulator)
        # the broker is a supervised component: stop_on_exit stopped it

    def healthy(self) -> bool:
        report = self.agent.report()
        states = [o["state"] for o in report["observers"]]
        return not report["violated"] and states.count("ok") >= len(states) - 0

    # -- faults -------------------------------------------------------------------
    def inject(self, name: str) -> None:
        fault = FAULTS_BY_NAME.get(name)
        if fault is None:
            raise CandiagError(f"unknown fault {name}; known faults: {', '.join(FAULTS_BY_NAME)}")
        if fault.how == "kill":
            self._signal(fault.target, signal.SIGKILL)
        elif fault.how == "broker":
            self._signal(fault.target, signal.SIGTERM)
        elif fault.how == "node":
            self._node(fault.target, fault.payload)
        elif fault.how == "service":
            self._publish(f"candiag/inject/{fault.target}", fault.payload)

    def _signal(self, component: str, sig: signal.Signals) -> None:
        pid = self.agent.supervisor.pid(component)
        if pid is None:
            raise CandiagError(f"{component} is not running")
        os.kill(pid, sig)

    def _node(self, node: str, payload: dict) -> None:
        assert self.emulator is not None
        switch_node(self.emulator, node, payload)

    def _publish(self, topic: str, payload: dict) -> None:
        import paho.mqtt.client as mqtt

        if self._publisher is None:
            client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"candiag-demo-{os.getpid()}",
                                 protocol=mqtt.MQTTv311)
            client.connect("127.0.0.1", self.port)
            client.loop_start()
            self._publisher = client
        info = self._publisher.publish(topic, json.dumps(payload), qos=1)
        info.wait_for_publish(timeout=2.0)


def start_emulator(path: Path, bus: BusChoice, workdir: Path) -> subprocess.Popen[str]:
    """``candiag emulate`` running the emulated nodes of the model at
    ``path`` on ``bus``, its fault switches on stdin, its output in
    ``workdir/emulate.log``."""
    return subprocess.Popen(
        [sys.executable, "-m", "candiag", "emulate", str(path), "--interface", bus.interface,
         "--channel", bus.channel, "--control", "stdin"],
        stdin=subprocess.PIPE, stdout=open(workdir / "emulate.log", "w"),
        stderr=subprocess.STDOUT, text=True, start_new_session=True)


def switch_node(emulator: subprocess.Popen[str], node: str, payload: dict) -> None:
    """Flip a fault switch of one emulated node (a JSON line on stdin)."""
    assert emulator.stdin is not None
    emulator.stdin.write(json.dumps({"node": node, **payload}) + "\n")
    emulator.stdin.flush()


def stop_emulator(emulator: subprocess.Popen[str]) -> None:
    """SIGINT, killed after 5 s."""
    if emulator.poll() is not None:
        return
    try:
        emulator.send_signal(signal.SIGINT)
        emulator.wait(timeout=5)
    except subprocess.TimeoutExpired:
        emulator.kill()
        emulator.wait()


def wait_for(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()
